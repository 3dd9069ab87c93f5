"""The task suite (the paper's Franka study, its Table 4 and Figure 4) and its scenes.

Each task draws an episode from a seed: object kinds, colours and placements, the instruction
naming the goal, and the goal itself (which object goes into which container). Success is read
from the simulator state by `sim.env.PandaEnv.success`.

Scenes change the appearance or geometry, never the task: `base` has its own grey-green mat,
`b1` a uniform yellow mat, `b2` a blue-yellow checker mat, `d` raises the table by 4 cm. Only
`base` is meant for training data; the others test generalization.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from sim import scene as S
from sim.scene import EpisodeLayout, ObjectSpec

SCENES = ("base", "b1", "b2", "d")
# Shifts for choosing a lever's strength (sim/scene.py), kept apart from the evaluated SCENES.
SELECTION_SCENES = ("v1", "v2", "v3")

PICKABLE = ("cube", "cylinder")
OBJECT_COLORS = ("red", "green", "blue", "purple", "orange", "pink", "cyan")
CONTAINER_COLORS = ("white", "black", "blue", "red", "green")
POUR_BALLS = 6
POUR_MIN_BALLS = 4  # success: at least 4 of the 6 balls end up inside the bowl


@dataclass
class Goal:
    """Object `obj` must end inside container `container` (indices into layout.objects)."""

    obj: int
    container: int


@dataclass
class Episode:
    task: str
    seed: int
    layout: EpisodeLayout
    instruction: str
    goals: list[Goal] = field(default_factory=list)
    # pick-pour: the cup, the balls, and the bowl they must reach
    cup: int | None = None
    balls: tuple[int, ...] = ()
    min_balls: int = 0


@dataclass(frozen=True)
class TaskSpec:
    name: str
    description: str
    max_steps: int  # control steps at 10 Hz
    sample: Callable[[np.random.Generator, str, int], Episode]

    def __post_init__(self):
        if self.max_steps <= 0:
            raise ValueError(f"max_steps ({self.max_steps}) must be positive for task {self.name!r}")


def _place(rng: np.random.Generator, kinds: list[str], margin: float = 0.025,
           tries: int = 2000) -> list[tuple[float, float]]:
    """Non-overlapping positions in the workspace for footprints of the given kinds."""
    (x0, x1), (y0, y1) = S.WORKSPACE
    for _ in range(tries):
        placed: list[tuple[float, float]] = []
        for kind in kinds:
            r = S.FOOTPRINT[kind]
            for _ in range(200):
                p = (float(rng.uniform(x0 + r * 0.5, x1 - r * 0.5)), float(rng.uniform(y0 + r * 0.5, y1 - r * 0.5)))
                if all(np.hypot(p[0] - q[0], p[1] - q[1]) > r + S.FOOTPRINT[k] + margin
                       for q, k in zip(placed, kinds)):
                    placed.append(p)
                    break
            else:
                break
        if len(placed) == len(kinds):
            return placed
    raise RuntimeError(f"could not place {kinds} in the workspace {S.WORKSPACE}")


def _yaw(rng: np.random.Generator) -> float:
    return float(rng.uniform(-np.pi, np.pi))


def _choose(rng: np.random.Generator, options, exclude=()):
    pool = [o for o in options if o not in exclude]
    return pool[int(rng.integers(len(pool)))]


def _put_phrase(rng: np.random.Generator, obj: str, container: str) -> str:
    templates = ("put the {o} in the {c}", "place the {o} into the {c}", "pick up the {o} and put it in the {c}")
    return templates[int(rng.integers(len(templates)))].format(o=obj, c=container)


def sample_easy_pick(rng: np.random.Generator, scene: str, seed: int) -> Episode:
    kind = _choose(rng, PICKABLE)
    bowl_color = _choose(rng, CONTAINER_COLORS)
    obj_color = _choose(rng, OBJECT_COLORS, exclude=(bowl_color,))
    (po, pb) = _place(rng, [kind, "bowl"])
    layout = EpisodeLayout(scene, [ObjectSpec(kind, obj_color, po, _yaw(rng)),
                                   ObjectSpec("bowl", bowl_color, pb)])
    return Episode("easy-pick", seed, layout, _put_phrase(rng, layout.objects[0].name, "bowl"), [Goal(0, 1)])


def sample_multi_pick(rng: np.random.Generator, scene: str, seed: int) -> Episode:
    n_distractors = int(rng.integers(2, 5))
    bowl_color = _choose(rng, CONTAINER_COLORS)
    colors = [c for c in OBJECT_COLORS if c != bowl_color]
    # Distinct (kind, colour) pairs, and the target's colour is unique among the objects so that
    # "the red cube" names exactly one object even when read by colour alone.
    target = (_choose(rng, PICKABLE), _choose(rng, colors))
    others: list[tuple[str, str]] = []
    while len(others) < n_distractors:
        cand = (_choose(rng, PICKABLE), _choose(rng, colors, exclude=(target[1],)))
        if cand not in others:
            others.append(cand)
    objs = [target] + others
    order = rng.permutation(len(objs))  # the target is not always nearest the same spot
    kinds = [objs[i][0] for i in order] + ["bowl"]
    places = _place(rng, kinds)
    specs = [ObjectSpec(objs[i][0], objs[i][1], places[k], _yaw(rng)) for k, i in enumerate(order)]
    specs.append(ObjectSpec("bowl", bowl_color, places[-1]))
    target_index = int(np.where(order == 0)[0][0])
    layout = EpisodeLayout(scene, specs)
    return Episode("multi-pick", seed, layout, _put_phrase(rng, specs[target_index].name, "bowl"),
                   [Goal(target_index, len(specs) - 1)])


def sample_multi_goal(rng: np.random.Generator, scene: str, seed: int) -> Episode:
    n = int(rng.integers(2, 4))
    bowl_colors = list(rng.choice(CONTAINER_COLORS, size=n, replace=False))
    colors = [c for c in OBJECT_COLORS if c not in bowl_colors]
    obj_colors = list(rng.choice(colors, size=n, replace=False))
    kinds = [_choose(rng, PICKABLE) for _ in range(n)]
    places = _place(rng, kinds + ["bowl"] * n, margin=0.02)
    specs = [ObjectSpec(k, str(c), p, _yaw(rng)) for k, c, p in zip(kinds, obj_colors, places[:n])]
    specs += [ObjectSpec("bowl", str(c), p) for c, p in zip(bowl_colors, places[n:])]
    assignment = rng.permutation(n)
    goals = [Goal(i, n + int(assignment[i])) for i in range(n)]
    parts = [f"the {specs[g.obj].name} in the {specs[g.container].name}" for g in goals]
    text = "put " + (", ".join(parts[:-1]) + " and " + parts[-1])
    return Episode("multi-goal", seed, EpisodeLayout(scene, specs), text, goals)


def sample_pick_pour(rng: np.random.Generator, scene: str, seed: int) -> Episode:
    cup_color = _choose(rng, OBJECT_COLORS)
    bowl_color = _choose(rng, CONTAINER_COLORS, exclude=(cup_color,))
    ball_color = _choose(rng, ("orange", "green", "purple", "red", "blue"), exclude=(cup_color,))
    (pc, pb) = _place(rng, ["cup", "bowl"], margin=0.06)
    specs = [ObjectSpec("cup", cup_color, pc), ObjectSpec("bowl", bowl_color, pb)]
    # The balls start inside the cup, stacked in two layers of three.
    r_in = S.CUP_RADIUS - S.CUP_WALL
    ring = r_in - S.BALL_RADIUS - 0.001
    for k in range(POUR_BALLS):
        a = 2 * np.pi * (k % 3) / 3 + (k // 3) * np.pi / 3
        specs.append(ObjectSpec("ball", ball_color, (pc[0] + ring * np.cos(a), pc[1] + ring * np.sin(a)),
                                z=0.006 + (k // 3) * 2.1 * S.BALL_RADIUS))
    templates = ("pour the balls from the {c} into the {b}", "pick up the {c} and pour the balls into the {b}")
    text = templates[int(rng.integers(len(templates)))].format(c=specs[0].name, b=specs[1].name)
    return Episode("pick-pour", seed, EpisodeLayout(scene, specs), text, cup=0,
                   balls=tuple(range(2, 2 + POUR_BALLS)), min_balls=POUR_MIN_BALLS)


TASKS: dict[str, TaskSpec] = {
    t.name: t
    for t in (
        TaskSpec("easy-pick", "put one object into a bowl", 120, sample_easy_pick),
        TaskSpec("multi-pick", "put the named object into the bowl, among 2-4 distractors", 150, sample_multi_pick),
        TaskSpec("multi-goal", "put two or three objects into their named containers", 330, sample_multi_goal),
        TaskSpec("pick-pour", f"pour the balls of a cup into a bowl (>= {POUR_MIN_BALLS} of {POUR_BALLS})", 200,
                 sample_pick_pour),
    )
}


def check_task(name: str) -> str:
    """The task name itself, or a ValueError that names the tasks there are (ours, or
    metaworld/<task>: sim/metaworld_suite.py)."""
    from sim.metaworld_suite import TASKS as METAWORLD_TASKS, is_metaworld

    if is_metaworld(name):
        if name.split("/", 1)[1] not in METAWORLD_TASKS:
            raise ValueError(f"unknown Meta-World task {name!r}; `geosem collect --list` lists them")
        return name
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; expected one of {', '.join(TASKS)} or metaworld/<task>")
    return name


def task_list(name: str) -> list[str]:
    """A task, or a task set (metaworld/mt10, metaworld/mt50), as the list of its tasks."""
    from sim.metaworld_suite import expand, is_metaworld

    return expand(name) if is_metaworld(name) else [name]


def suite_of_task(name: str):
    """The schema.Suite a task's episodes are recorded in."""
    from geosem_common.schema import GEOSEM, METAWORLD
    from sim.metaworld_suite import is_metaworld

    return METAWORLD if is_metaworld(check_task(name)) else GEOSEM


def check_scene(name: str) -> str:
    """The scene name itself, or a ValueError that names the scenes there are."""
    if name not in SCENES + SELECTION_SCENES:
        raise ValueError(f"unknown scene {name!r}; expected one of {', '.join(SCENES + SELECTION_SCENES)}")
    return name


def sample_episode(task: str, scene: str, seed: int) -> Episode:
    check_task(task)
    check_scene(scene)
    rng = np.random.default_rng(seed)
    return TASKS[task].sample(rng, scene, seed)


def inside_container(pos: np.ndarray, container_pos: np.ndarray) -> bool:
    """A point is inside a bowl when it is within the inner radius and below the rim."""
    r_in = S.BOWL_RADIUS - S.BOWL_WALL
    dx, dy, dz = pos - container_pos
    return bool(np.hypot(dx, dy) < r_in and -0.005 < dz < S.BOWL_WALL_HEIGHT + 0.005)
