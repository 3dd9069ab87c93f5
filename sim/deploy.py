"""Deployment on the simulated robot: a fixed-rate control loop driving a policy over a socket.

The loop is the one a real robot would run (the simulator stands in for the robot and its
cameras): every tick of the task's control rate (10 Hz) it takes the next action from the current
chunk, or, when the chunk is used up, sends the observation to the policy server and waits for a
new chunk; then it applies the action and sleeps until the next tick. The policy runs in its own
process (`sim.policy_server`), so the same client loop could talk to a policy on another machine.

Measured per episode: the end-to-end latency of each request (observation sent -> chunk
received), the policy's own inference time, and the loop's jitter (tick start times against the
ideal schedule). Everything is logged to a rerun recording (`DeployLogger`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from geosem_common.schema import ACTION_DIM, CAMERAS
from sim.evaluate import actions_to_execute, divergence_reason, is_expert, reset_policy

# --------------------------------------------------------------------------------------------
# rerun logging


class DeployLogger:
    """Writes one deployment episode to a rerun recording.

    Observations go through `sim.visualize` (the same layout and class colours as `geosem
    dataset view`); the deploy-specific entities are added here. Timelines: "step" (control
    tick) and "time" (simulated seconds).

        world/<cam> (Transform3D; Pinhole, static)                     every tick (the wrist moves)
        world/<cam>/rgb, world/<cam>/depth, world/<cam>/seg            every tick
        world/tcp (Points3D), world/tcp_path (LineStrips3D)            every tick
        world/action_chunk (LineStrips3D), world/action_chunk/points   each new chunk
        action/<component> (Scalars; action/gripper = the command)     every tick
        state/<key>/<i> (Scalars; e.g. state/gripper_opening/0)        every tick
        plots/latency_ms/end_to_end, plots/latency_ms/inference        each new chunk
        plots/loop_period_ms                                           every tick
        predictions/future_<k>/depth, predictions/future_<k>/seg       each new chunk, when the
                                                                       policy has its aux heads
    The annotation context (class id -> name, colour) is logged once at the root, so every
    segmentation image, observed or predicted, shows class names. Images sit under their camera's
    pinhole, so the 3D view shows each camera's frustum with its image in the robot's base frame.
    """

    def __init__(self, rrd: str | None = None, spawn: bool = False, application_id: str = "geosem_deploy"):
        import rerun as rr

        self.rr = rr
        self.rec = rr.RecordingStream(application_id)
        sinks = []
        if rrd is not None:
            sinks.append(rr.FileSink(str(rrd)))
        if spawn:
            rr.spawn(connect=False)  # start a viewer; a GrpcSink then streams to it
            sinks.append(rr.GrpcSink())
        self.enabled = bool(sinks)
        if self.enabled:
            self.rec.set_sinks(*sinks)
        self.path: list[np.ndarray] = []
        self.intrinsics: dict[str, np.ndarray] = {}
        self._cameras_logged = False

    def start(self, task: str, variant: str, seed: int, instruction: str, policy: str, intrinsics=None) -> None:
        if not self.enabled:
            return
        from sim.visualize import log_class_table

        rr = self.rr
        self.intrinsics = {c: np.asarray(k, np.float64) for c, k in (intrinsics or {}).items()}
        log_class_table(self.rec)
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)  # robot base frame
        text = f"task: {task}  variant: {variant}  seed: {seed}\npolicy: {policy}\ninstruction: {instruction}"
        self.rec.log("episode", rr.TextDocument(text), static=True)

    def _time(self, step: int, hz: float) -> None:
        self.rec.set_time("step", sequence=step)
        self.rec.set_time("time", duration=step / hz)

    def observation(self, step: int, hz: float, obs: dict) -> None:
        if not self.enabled:
            return
        from sim.visualize import log_cameras, log_observation

        rr = self.rr
        if not self._cameras_logged and self.intrinsics:
            first = next(c for c in CAMERAS if f"{c}_rgb" in obs)
            log_cameras(self.rec, self.intrinsics, obs[f"{first}_rgb"].shape[:2], prefix="world")
            self._cameras_logged = True
        self._time(step, hz)
        log_observation(self.rec, obs, prefix="world")
        self.path.append(np.asarray(obs["ee_pos"], np.float32))
        if len(self.path) >= 2:
            self.rec.log("world/tcp_path", rr.LineStrips3D([np.stack(self.path)], radii=0.002, colors=[(255, 140, 0)]))

    def chunk(self, step: int, hz: float, chunk: np.ndarray, n_exec: int, latency_s: float, roundtrip_s: float, aux) -> None:
        if not self.enabled:
            return
        rr = self.rr
        self._time(step, hz)
        pos = chunk[:, :3]  # (n, 3) TCP targets, m, robot base frame
        self.rec.log("world/action_chunk", rr.LineStrips3D([pos], radii=0.003, colors=[(30, 144, 255)]))
        colors = [(30, 144, 255) if i < n_exec else (160, 160, 160) for i in range(len(pos))]  # executed vs not
        self.rec.log("world/action_chunk/points", rr.Points3D(pos, radii=0.005, colors=colors))
        self.rec.log("plots/latency_ms/end_to_end", rr.Scalars(1e3 * roundtrip_s))
        self.rec.log("plots/latency_ms/inference", rr.Scalars(1e3 * latency_s))
        if aux:
            self._aux(aux)

    def _aux(self, aux: dict) -> None:
        rr = self.rr
        depth, seg = aux.get("depth"), aux.get("seg")
        for k in range(len(depth) if depth is not None else 0):  # depth: (K, Ho, Wo) m, cameras side by side
            self.rec.log(f"predictions/future_{k + 1}/depth", rr.DepthImage(np.asarray(depth[k], np.float32), meter=1.0))
        for k in range(len(seg) if seg is not None else 0):  # seg: (K, Ho, Wo) class ids
            self.rec.log(f"predictions/future_{k + 1}/seg", rr.SegmentationImage(np.asarray(seg[k], np.uint8)))

    def action(self, step: int, hz: float, action: np.ndarray, period_s: float | None) -> None:
        if not self.enabled:
            return
        from sim.visualize import log_action

        self._time(step, hz)
        log_action(self.rec, action, prefix="action")
        if period_s is not None:
            self.rec.log("plots/loop_period_ms", self.rr.Scalars(1e3 * period_s))

    def close(self) -> None:
        if self.enabled:
            self.rec.flush()
            self.rec.disconnect()


# --------------------------------------------------------------------------------------------
# The control loop


@dataclass
class DeployReport:
    task: str
    variant: str
    seed: int
    success: bool
    steps: int
    failure: str | None
    control_hz: float
    roundtrip_s: list = field(default_factory=list)  # per request, observation sent -> chunk back
    inference_s: list = field(default_factory=list)  # per request, inside the policy
    tick_error_s: list = field(default_factory=list)  # per tick, start time - scheduled start
    periods_s: list = field(default_factory=list)  # per tick, time since the previous tick
    overruns: int = 0  # ticks that started late by more than a whole period
    warmup_s: float | None = None  # the discarded first request (lazy loading), if any

    def summary(self) -> dict:
        def stats_ms(xs):
            if not xs:
                return None
            a = 1e3 * np.asarray(xs)
            return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "max": float(a.max())}

        period = 1.0 / self.control_hz
        jitter = [abs(p - period) for p in self.periods_s]
        return {
            "success": self.success,
            "steps": self.steps,
            "failure": self.failure,
            "requests": len(self.roundtrip_s),
            "end_to_end_ms": stats_ms(self.roundtrip_s),
            "inference_ms": stats_ms(self.inference_s),
            "period_jitter_ms": stats_ms(jitter),
            "overruns": self.overruns,
            "warmup_s": self.warmup_s,
        }

    def format(self) -> str:
        s = self.summary()
        outcome = "success" if self.success else f"failure ({self.failure})"
        lines = [f"{self.task}/{self.variant} seed {self.seed}: {outcome} after {self.steps} steps"]
        if self.warmup_s is not None:
            lines.append(f"  warm-up request (before the loop): {1e3 * self.warmup_s:.0f} ms")
        for name, key in (("end-to-end latency", "end_to_end_ms"), ("policy inference", "inference_ms")):
            if s[key]:
                lines.append(f"  {name}: median {s[key]['median']:.1f} ms, p95 {s[key]['p95']:.1f} ms over {s['requests']} requests")
        if s["period_jitter_ms"]:
            j = s["period_jitter_ms"]
            lines.append(
                f"  loop at {self.control_hz:g} Hz: period jitter median {j['median']:.1f} ms, p95 {j['p95']:.1f} ms, "
                f"{self.overruns} overrun ticks"
            )
        return "\n".join(lines)


def run_deploy(
    task: str,
    variant: str,
    seed: int,
    policy,
    n_action_steps: int | None = None,
    *,
    logger: DeployLogger | None = None,
    resolution: int = 96,
    max_steps: int | None = None,
    realtime: bool = True,
    warmup: bool = True,
    label: str = "",
) -> DeployReport:
    """Run one episode at the task's control rate and return its outcome and timings.

    policy: a PolicyClient (or any policy; EXPERT for the scripted expert, which reads the
    simulator's privileged state and so runs in this process). realtime=False skips the sleeps
    (the same actions, as fast as the machine allows; for tests). warmup: send one discarded
    request before the loop so that lazy loading does not count as control latency.
    """
    from sim.env import CONTROL_HZ, SimulationDiverged, make_env

    env = make_env(task, variant=variant, resolution=resolution)
    hz = float(getattr(env, "control_hz", CONTROL_HZ))
    period = 1.0 / hz
    limit = max_steps if max_steps is not None else int(env.max_steps)
    obs = env.reset(seed)
    actor = env.expert() if is_expert(policy) else policy
    report = DeployReport(task, variant, int(seed), False, 0, None, hz)
    if warmup:
        # One discarded request before the clock starts, as a robot would do: a policy's first call
        # loads what it builds lazily (a checkpoint's text encoder: seconds), which is start-up,
        # not control latency. The reset after it makes the episode the same as without.
        reset_policy(actor, seed)
        t0 = time.perf_counter()
        actor.act(obs)
        report.warmup_s = time.perf_counter() - t0
    reset_policy(actor, seed)
    if logger is not None:
        logger.start(task, variant, seed, str(env.instruction), label, getattr(env, "intrinsics", None))
        logger.observation(0, hz, obs)

    queue: list[np.ndarray] = []
    done = False
    next_tick = time.perf_counter()
    last_tick = None
    while not done and report.steps < limit:
        tick = time.perf_counter()
        report.tick_error_s.append(tick - next_tick)
        if last_tick is not None:
            report.periods_s.append(tick - last_tick)
        last_tick = tick
        step = report.steps
        if not queue:
            t0 = time.perf_counter()
            chunk = np.asarray(actor.act(obs), dtype=np.float32).reshape(-1, ACTION_DIM)
            roundtrip = time.perf_counter() - t0
            inference = getattr(actor, "last_latency_s", None)
            report.roundtrip_s.append(roundtrip)
            report.inference_s.append(float(inference) if inference is not None else roundtrip)
            if not np.all(np.isfinite(chunk)):
                report.failure = f"policy returned non-finite actions at step {step}"
                break
            queue = list(chunk[: actions_to_execute(actor, len(chunk), n_action_steps)])
            if logger is not None:
                # Draw the whole predicted chunk when the policy tells it (it may return only the
                # part it wants executed).
                predicted = getattr(actor, "last_predicted", None)
                predicted = chunk if predicted is None else np.asarray(predicted, np.float32).reshape(-1, ACTION_DIM)
                logger.chunk(step, hz, predicted, len(queue), report.inference_s[-1], roundtrip,
                             getattr(actor, "last_aux", None))
        action = queue.pop(0)
        try:
            obs, done, _ = env.step(action)
        except SimulationDiverged as e:
            report.failure = divergence_reason(step, e)
            break
        report.steps += 1
        if logger is not None:
            logger.action(step, hz, action, report.periods_s[-1] if report.periods_s else None)
            logger.observation(report.steps, hz, obs)
        # Keep the schedule: sleep to the next tick; after an overrun, restart the schedule from
        # now instead of firing a burst of late ticks (a robot would see that burst as a jump).
        next_tick += period
        now = time.perf_counter()
        if now > next_tick + period:
            report.overruns += 1
            next_tick = now
        elif realtime and next_tick > now:
            time.sleep(next_tick - now)
        if not realtime:
            next_tick = time.perf_counter()

    if report.failure is None:
        report.success = bool(env.success())
        if not report.success:
            report.failure = f"step limit ({limit}) reached" if report.steps >= limit else "episode ended without success"
    return report
