"""Closed-loop evaluation: run policies on seeded episodes of the simulated tasks and score them.

The protocol (Fast-WAM's LIBERO protocol, the paper's base model) is the episode loop of
`sim.loop`: observe, ask the policy for its action chunk, execute the first ``n_action_steps``
actions (by default a third of the chunk, ``geosem_common.policy.default_n_action_steps``),
observe again and replan, until the task succeeds or its step limit is reached. Success is
decided by the simulator.

Episode ``i`` of a call with base seed ``S`` uses ``sim.seeds.episode_seed(S, i, "eval")``: the
evaluation half of the seed range, disjoint from every collection seed, and the same seed for every
policy, so that several checkpoints in one call are compared on identical episodes.

    config.py    EvalConfig (tasks x scenes x episodes, the protocol) and the jobs it plans
    episode.py   run_episode: one episode through the loop, timed, as an EpisodeRecord
    pool.py      the per-process runner and the worker pool
    log.py       eval_info.json: written atomically after every episode, resumed from
    stats.py     Wilson intervals and the per-cell aggregates
    table.py     the terminal table
    video.py     mp4s of episodes
    evaluate.py  evaluate(): the entry point that ties them together

Policies are given as picklable factories (``functools.partial(WAMPolicy, path)``, a class, ...)
or the string ``EXPERT`` for the environment's scripted expert. This package never imports
``model``: the CLI builds the factories.
"""
