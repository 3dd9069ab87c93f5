"""evaluate(): every policy on every (task, scene, episode) of a config, resumable from a folder."""

from __future__ import annotations

import contextlib
import itertools
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from geosem_common.lifetime import interrupt_handled, remove_stale_partials_in
from geosem_common.outputs import DiskFull, OutputLock
from geosem_common.policy import PolicyFactory
from sim.evaluation.config import EvalConfig, count_jobs, iter_jobs
from sim.evaluation.episode import EpisodeRecord
from sim.evaluation.log import EVAL_INFO, EvalLog, record_order
from sim.evaluation.pool import EpisodeRunner, run_pool, slug
from sim.evaluation.stats import summarize
from sim.evaluation.table import format_table


@dataclass
class EvalResult:
    records: list[EpisodeRecord]
    summary: dict
    table: str
    path: Path | None
    interrupted: bool = False


def _progress_postfix(tally: dict[str, list[int]]) -> str:
    parts = [f"{slug(k)[-16:]} {100 * s / n:.0f}% ({s}/{n})" for k, (s, n) in tally.items() if n]
    return "success " + " | ".join(parts) if parts else ""


def evaluate(
    config: EvalConfig,
    policies: dict[str, PolicyFactory | str],
    out: str | Path | None = None,
    *,
    policy_info: dict[str, dict] | None = None,
    progress: bool = True,
    max_new_episodes: int | None = None,
    rerun: bool = False,
) -> EvalResult:
    """Evaluate every policy on every (task, scene, episode) of config; resume from `out`.

    policies: label -> picklable zero-argument factory, or EXPERT.
    policy_info: label -> its eval_info.json entry (describe_policy); its "fingerprint" keys the
    records, so a changed checkpoint at a path evaluated before raises EvalResumeError unless
    `rerun`, which evaluates it again in place of its old episodes.
    max_new_episodes: stop after this many newly run episodes (a deterministic interruption,
    used by tests and for a quick look); the result is marked interrupted.
    KeyboardInterrupt stops the workers; finished episodes stay in eval_info.json and the result
    comes back marked interrupted. `out` is locked while the evaluation writes it (OutputBusy
    for a second writer); a full disk raises DiskFull, with eval_info.json as last written.
    """
    out = Path(out) if out is not None else None
    with OutputLock(out, "geosem eval") if out is not None else contextlib.nullcontext():
        try:
            return _evaluate(config, policies, out, policy_info, progress, max_new_episodes, rerun)
        except DiskFull as e:
            if out is not None:
                remove_stale_partials_in(out / "videos")  # the videos the stopped workers were writing
            if out is not None and e.path != out / EVAL_INFO:  # a video: eval_info.json holds what finished
                e = e.replace(kept=f"the episodes recorded before are kept in {out / EVAL_INFO}")
            raise e.replace(kept=f"{e.kept}; free some space and run it again with the same output folder "
                                 "to continue") from None


def _evaluate(config: EvalConfig, policies: dict, out: Path | None, policy_info: dict | None, progress: bool,
              max_new_episodes: int | None, rerun: bool) -> EvalResult:
    labels = list(policies)
    log = EvalLog(out, config, policy_info or {k: {} for k in labels}, rerun=rerun)
    log.remove_leftovers()
    done = log.selected(config, labels)
    n_pending = count_jobs(config, labels) - len(done)
    n_jobs = n_pending if max_new_episodes is None else min(n_pending, max_new_episodes)
    jobs = itertools.islice((j for j in iter_jobs(config, labels) if not log.done(j)), n_jobs)
    video_dir = out / "videos" if (out is not None and config.videos) else None
    tally = {k: [0, 0] for k in labels}
    for r in done:
        tally[r.policy][0] += int(r.success)
        tally[r.policy][1] += 1

    bar = tqdm(total=n_jobs, desc="eval", unit="ep", disable=not progress, dynamic_ncols=True)
    interrupted = n_jobs < n_pending

    def finished(record: EpisodeRecord) -> None:
        log.add(record)
        tally[record.policy][0] += int(record.success)
        tally[record.policy][1] += 1
        bar.set_postfix_str(_progress_postfix(tally), refresh=False)
        bar.update(1)

    try:
        if config.workers == 1 or n_jobs <= 1:
            runner = EpisodeRunner(policies, config, video_dir)
            try:
                for job in jobs:
                    finished(runner.run(job))
            finally:
                runner.close()
        else:
            run_pool(jobs, n_jobs, policies, config, video_dir, finished)
    except KeyboardInterrupt:
        interrupt_handled()
        interrupted = True
    finally:
        bar.close()
    log.write()  # (every record was written as it came; this writes a folder that had none to run)

    records = log.selected(config, labels)
    summary = summarize(records)
    return EvalResult(
        records=sorted(records, key=record_order),
        summary=summary,
        table=format_table(summary, config.tasks, config.scenes, labels),
        path=log.path,
        interrupted=interrupted,
    )
