"""The goal library: the paper's evaluation goals as *fold programs*.

A fold program is a sequence of folds in the flat towel's own frame (metres, axes of
:mod:`envs.camera`, origin at the towel's centre), executed from a flat towel. ``run_program`` finds
where the towel lies in the first observation (``envs.appearance.locate_flat_towel``: centre and turn,
to well under a pixel) and places the program on it, as a person or a scripted robot folds the corner
of the towel wherever the towel is: a program run in fixed workspace coordinates on a towel turned by
2 deg turns the diagonal crease against the towel, about 7 mm at the corners (on the physical
backend the triangle then missed its goal in 5 of 20 trials by a strip along the crease, and in none
of 20 placed: ``docs/log.md``). Running a program on any backend gives that backend's goal image and goal
state (``make_goal``: ``run_program`` from the flat start, every fold required to come out OK).
Programs are written for the paper's 30 cm towel and scale with the env's ``towel_size``.

Every fold picks an edge or a corner of the towel (the outermost layer there), which is how a robot
makes a clean fold: the picked edge travels over the crease, the bisector of pick and place. An
interior pick with half the distance has the same crease, and on the analytic model the same
result, so each goal is also reachable with the training bins (angles in multiples of 45 deg,
distances 6.5 / 13 / 26 cm); a pinched interior point on real cloth leaves the part beyond the pick
hanging under the gripper instead. One pick is the exception: the double triangle's second fold
would pick a tip that lies on the first fold's crease, off the fabric mask once folded, so it picks
4.5 cm in along that crease and 3 cm into the triangle (``double_triangle``).

Paper goals (Lee et al. 2020, Fig. 3):

* ``small_inward``: the bottom-right corner folded a little inward (6.5 cm along the diagonal).
* ``double_inward``: two opposite corners (bottom-right, top-left) folded inward 13 cm each.
* ``four_corners_inward``: all four corners folded 13 cm toward the centre (b's two, then the other
  two; "multiple folds of different angles" with one distance, as the paper's policy made it with the
  training bins).
* ``triangle``: folded once along the diagonal (bottom-right half over the top-left half).
* ``double_straight``: folded in half (right over left), then in half again (top over bottom):
  a quarter square of four layers.
* ``double_triangle``: the triangle, then folded in half again along its symmetry axis: four layers.

Test-time goals, each needing a bin absent from training (paper Fig. 6):

* ``edge_22deg``: the right edge folded 13 cm inward at 157.5 deg (needs 16 rotation bins).
* ``edge_19cm``: the right edge folded 19.5 cm inward (needs scale 2/3: 13 cm / 0.667).
* ``four_corners_centre``: the four corners folded so their tips meet at the centre, a diamond
  (its creases need folds longer than 13 cm and shorter than 26 cm: scale 2/3, 19.5 cm).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from envs.appearance import FlatTowelPose, locate_flat_towel
from envs.base import FoldEnv, FoldStatus, ResetMode, fold_action, reset_request
from envs.pictures import draw_fold_arrow, image_sheet, save_png, upscale

__all__ = [
    "Fold",
    "FoldProgram",
    "GoalResult",
    "GOALS",
    "PAPER_GOALS",
    "TEST_TIME_GOALS",
    "double_triangle",
    "PROGRAM_TOWEL_SIZE",
    "fold_to_action",
    "get_goal",
    "GoalProgramFailed",
    "make_goal",
    "place_program",
    "run_program",
    "save_goal_sheet",
]

PROGRAM_TOWEL_SIZE = 0.30  # the programs below are written for the paper's 30 cm towel
_D = math.sqrt(0.5)  # cos 45 deg


@dataclass(frozen=True)
class Fold:
    """One fold: pick point ``(x, y)`` in metres, angle in radians, distance in metres."""

    pick: tuple[float, float]
    angle: float
    distance: float

    def with_distance(self, distance: float) -> "Fold":
        """The fold with the same crease (bisector of pick and place) and another distance: the pick
        moves along the fold direction by half the difference."""
        shift = 0.5 * (self.distance - distance)
        c, s = math.cos(self.angle), math.sin(self.angle)
        return Fold((self.pick[0] + shift * c, self.pick[1] + shift * s), self.angle, distance)

    def scaled(self, factor: float) -> "Fold":
        return Fold((self.pick[0] * factor, self.pick[1] * factor), self.angle, self.distance * factor)

    def placed(self, pose: FlatTowelPose) -> "Fold":
        """The fold on a towel lying at ``pose``: from the towel's frame to workspace coordinates."""
        c, s = math.cos(pose.angle), math.sin(pose.angle)
        x, y = self.pick
        pick = (pose.x + c * x - s * y, pose.y + s * x + c * y)
        return Fold(pick, (self.angle + pose.angle) % (2 * math.pi), self.distance)


@dataclass(frozen=True)
class FoldProgram:
    name: str
    title: str
    folds: tuple[Fold, ...]
    description: str = ""
    test_time: bool = False
    layers: int = 2  # most layers anywhere in the result

    def for_towel(self, towel_size: float) -> tuple[Fold, ...]:
        factor = towel_size / PROGRAM_TOWEL_SIZE
        return tuple(f.scaled(factor) for f in self.folds)


def _corner_in(sx: int, sy: int, inset_along_diagonal: float, distance: float) -> Fold:
    """A fold of the corner ``(sx, sy)`` (signs) toward the centre, picked on the diagonal."""
    r = 0.15 * math.sqrt(2) - inset_along_diagonal
    pick = (sx * r * _D, sy * r * _D)
    return Fold(pick, math.atan2(-sy, -sx) % (2 * math.pi), distance)


EDGE_INSET = 0.014  # m: picks lie this far inside the towel's edge (corners: along the diagonal)
_HALF_DIAGONAL = 0.15 * math.sqrt(2)


def _corner_crease(sx: int, sy: int, crease_from_tip: float) -> Fold:
    """Fold the corner ``(sx, sy)`` (signs) toward the centre, the crease ``crease_from_tip`` metres
    from the tip along the diagonal, picked at the corner."""
    return _corner_in(sx, sy, EDGE_INSET, 2.0 * (crease_from_tip - EDGE_INSET))


_EDGE = 0.15 - EDGE_INSET
_FOUR_CORNERS = ((1, -1), (-1, 1), (1, 1), (-1, -1))  # b)'s two corners first


def _triangle_in_half(along: float, across: float) -> Fold:
    """The second fold of the double triangle: the triangle's top-right tip over its bottom-left tip,
    the crease its symmetry axis (the other diagonal).

    That tip lies on the first fold's crease, which stands up in a rounded loop that the colour mask
    leaves out, so a pick there snaps off the crease and the fingers hold one particle. The pick lies
    ``along`` metres in from the tip along the first crease and ``across`` metres into the triangle,
    where the two layers lie flat; the crease stays the same (the pick moves along the fold direction
    with the distance, then parallel to the crease). How often each pick repeats the goal on the
    physical backend: ``docs/log.md``."""
    fold = _corner_crease(1, 1, _HALF_DIAGONAL).with_distance(2.0 * (_HALF_DIAGONAL - along))
    return Fold((fold.pick[0] - across * _D, fold.pick[1] + across * _D), fold.angle, fold.distance)


def double_triangle(second_pick_along: float = 0.045, second_pick_across: float = 0.03) -> FoldProgram:
    """Goal f), the double triangle, with its second pick ``second_pick_along`` metres in from the
    triangle's tip along the first crease and ``second_pick_across`` metres across it into the
    triangle (``_triangle_in_half``); the goal library holds the defaults. ``(EDGE_INSET, 0)`` picks
    at the tip, on the crease, which the fabric mask leaves out. Every choice has the same crease, so on the analytic
    env the same result."""
    along, across = float(second_pick_along), float(second_pick_across)
    if not (math.isfinite(along) and 0.0 <= along < _HALF_DIAGONAL):
        raise ValueError(f"second_pick_along must be in [0, {_HALF_DIAGONAL:.3f}) m, got {second_pick_along!r}")
    if not (math.isfinite(across) and 0.0 <= across <= along * _D):
        raise ValueError(
            f"second_pick_across must be in [0, {along * _D:.4f}] m (inside the triangle, {along} m from its tip), "
            f"got {second_pick_across!r}"
        )
    return FoldProgram(
        "double_triangle", "f) double triangle",
        (_corner_crease(1, -1, _HALF_DIAGONAL), _triangle_in_half(along, across)),
        "the triangle, then its top-right half over its bottom-left half: four layers",
        layers=4,
    )


_PROGRAMS = [
    FoldProgram(
        "small_inward", "a) small inward", (_corner_in(1, -1, EDGE_INSET, 0.065),),
        "bottom-right corner folded 6.5 cm toward the centre",
    ),
    FoldProgram(
        "double_inward", "b) double inward", (_corner_in(1, -1, EDGE_INSET, 0.13), _corner_in(-1, 1, EDGE_INSET, 0.13)),
        "bottom-right and top-left corners folded 13 cm toward the centre",
    ),
    FoldProgram(
        "four_corners_inward", "c) four corners inward",
        # the paper's c) continues b): the other two corners folded the same 13 cm, a training bin
        tuple(_corner_in(sx, sy, EDGE_INSET, 0.13) for sx, sy in _FOUR_CORNERS),
        "all four corners folded 13 cm toward the centre: an octagon, the flaps' tips 5 cm short of the centre",
    ),
    FoldProgram(
        "triangle", "d) triangle", (_corner_crease(1, -1, _HALF_DIAGONAL),),
        "folded along the diagonal: bottom-right half over the top-left half",
    ),
    FoldProgram(
        "double_straight", "e) double straight",
        (Fold((_EDGE, 0.0), math.pi, 2 * _EDGE), Fold((-0.075, _EDGE), 1.5 * math.pi, 2 * _EDGE)),
        "right half over the left, then the top over the bottom: a quarter square of four layers",
        layers=4,
    ),
    double_triangle(),
    FoldProgram(
        "edge_22deg", "g) edge at 22.5 deg", (Fold((0.14, -0.05), math.pi - math.pi / 8, 0.13),),
        "right edge folded 13 cm inward at 157.5 deg, a crease 22.5 deg off the vertical (needs 16 rotation bins)",
        test_time=True,
    ),
    FoldProgram(
        "edge_19cm", "h) edge 19.5 cm", (Fold((0.14, 0.0), math.pi, 0.195),),
        "right edge folded 19.5 cm inward (needs scale 2/3)",
        test_time=True,
    ),
    FoldProgram(
        "four_corners_centre", "i) four corners to the centre",
        # creases at half the half-diagonal less 3 mm (clear of the flaps already folded), so the tips
        # land 6 mm short of the centre; folded 19.5 cm with the crease kept, the pick lies 5.6 mm in from the tip
        tuple(_corner_crease(sx, sy, _HALF_DIAGONAL / 2 - 0.003).with_distance(0.195) for sx, sy in _FOUR_CORNERS),
        "each corner folded toward the centre so the four tips (nearly) meet there: a diamond (needs scale 2/3)",
        test_time=True,
    ),
]

GOALS: dict[str, FoldProgram] = {p.name: p for p in _PROGRAMS}
PAPER_GOALS = tuple(p.name for p in _PROGRAMS if not p.test_time)
TEST_TIME_GOALS = tuple(p.name for p in _PROGRAMS if p.test_time)


def get_goal(name: str) -> FoldProgram:
    try:
        return GOALS[name]
    except KeyError:
        raise ValueError(f"unknown goal {name!r}; the goal library has {sorted(GOALS)}") from None


def fold_to_action(env: FoldEnv, fold: Fold) -> torch.Tensor:
    row, col = env.camera.world_to_pixel(*fold.pick)
    return fold_action(float(row), float(col), fold.angle, fold.distance)


@dataclass
class GoalResult:
    program: FoldProgram
    pixels: np.ndarray  # final RGB image: the goal image
    fabric_mask: np.ndarray
    state: dict[str, Any] | None  # env.get_state() after the last fold; None where the env has none (hardware)
    frames: list[np.ndarray] = field(default_factory=list)  # image before each fold and after the last
    actions: list[torch.Tensor] = field(default_factory=list)
    statuses: list[FoldStatus] = field(default_factory=list)
    final: Any = None  # the last step's "next" tensordict
    towel_pose: FlatTowelPose | None = None  # where the program was placed (None: workspace coordinates)


def place_program(
    env: FoldEnv, program: FoldProgram | str, fabric_mask: np.ndarray
) -> tuple[tuple[Fold, ...], FlatTowelPose | None]:
    """``program``'s folds for ``env``'s towel, placed on the flat towel that ``fabric_mask`` shows, and
    its pose; the folds in workspace coordinates and ``None`` when the mask shows no flat towel."""
    program = get_goal(program) if isinstance(program, str) else program
    folds = program.for_towel(env.towel_size)
    pose = locate_flat_towel(np.asarray(fabric_mask, bool), env.camera, env.towel_size)
    if pose is None:
        return folds, None
    return tuple(fold.placed(pose) for fold in folds), pose


def run_program(
    env: FoldEnv,
    program: FoldProgram | str,
    *,
    reset: ResetMode | str = ResetMode.FLAT,
    goal_pixels=None,
    locate: bool = True,
) -> GoalResult:
    """Reset the env (``reset``; FLAT for goal images), then execute ``program`` fold by fold.

    ``goal_pixels`` sets the episode's goal, so the steps report success against it. With ``locate``
    (the default) the program is placed on the towel as the first observation shows it (a flat towel
    of ``env.towel_size`` is required: a ``ValueError`` otherwise); ``locate=False`` runs it in fixed
    workspace coordinates, as if the towel lay exactly centred and square.
    """
    program = get_goal(program) if isinstance(program, str) else program
    td = env.reset(reset_request(reset, goal_pixels))
    result = GoalResult(program, td["pixels"].numpy(), td["fabric_mask"].numpy(), {}, [td["pixels"].numpy()])
    if not locate:
        folds = program.for_towel(env.towel_size)
    else:
        folds, result.towel_pose = place_program(env, program, result.fabric_mask)
        if result.towel_pose is None:
            raise ValueError(
                f"goal {program.name!r}: the first observation (reset {ResetMode.parse(reset).name}) shows no flat "
                f"{env.towel_size} m square towel to place the fold program on; run_program(..., locate=False) "
                "(and make_goal) runs it in workspace coordinates instead"
            )
    for fold in folds:
        action = fold_to_action(env, fold)
        td["action"] = action
        td = env.step(td)["next"]
        result.actions.append(action)
        result.statuses.append(FoldStatus(int(td["fold_status"])))
        result.frames.append(td["pixels"].numpy())
    result.pixels = td["pixels"].numpy()
    result.fabric_mask = td["fabric_mask"].numpy()
    result.state = env.get_state() if env.saves_state else None
    result.final = td
    return result


class GoalProgramFailed(ValueError):
    """No clean run of a goal's fold program on this env (and these settings): the goal cannot be made.
    A ``ValueError``, so the recipes report it as a one-line error (exit 2) like other bad settings."""


def make_goal(env: FoldEnv, program: FoldProgram | str, attempts: int = 3, *, locate: bool = True) -> GoalResult:
    """A goal image and state: ``program`` run from the exact flat start, every fold ``OK``.

    A fold the env flags (``SIM_UNSTABLE``: the towel was reset to flat; ``UNREACHABLE``; ...) would
    make a goal of something else -- on the physical backend a flat towel once stood in for the
    double-straight goal that way. Such a run is repeated from a jittered flat start (the env's small
    rotation/offset: the program is placed on the towel where it lies, and the success measure's
    registration absorbs the motion), ``attempts`` runs in all; then :class:`GoalProgramFailed` names
    the goal and every run's statuses. ``locate`` as in :func:`run_program`."""
    if attempts < 1:
        raise ValueError(f"attempts must be >= 1, got {attempts!r}")
    tried = []
    for i in range(attempts):
        reset = ResetMode.FLAT if i == 0 else ResetMode.FLAT_JITTERED
        result = run_program(env, program, reset=reset, locate=locate)
        if all(s == FoldStatus.OK for s in result.statuses):
            return result
        tried.append([s.name for s in result.statuses])
    raise GoalProgramFailed(
        f"goal {result.program.name!r}: no run of its fold program on {env.backend_name} came out with every fold OK "
        f"in {attempts} attempts (statuses per run: {tried})"
    )


def save_goal_sheet(env: FoldEnv, path, goals=None) -> tuple[dict[str, GoalResult], np.ndarray]:
    """Run every goal program on ``env`` and save one sheet: each goal's steps, folds drawn as arrows."""
    names = list(goals or GOALS)
    results = {name: make_goal(env, name) for name in names}
    width = max(len(r.frames) for r in results.values())
    images, titles = [], []
    for name, res in results.items():
        for i in range(width):
            if i < len(res.frames):
                frame = res.frames[i]
                if i < len(res.actions):
                    row, col, angle, dist = res.actions[i].tolist()
                    frame = draw_fold_arrow(upscale(frame), env.camera, row, col, angle, dist)
                images.append(frame)
                titles.append(res.program.title if i == len(res.frames) - 1 else f"{res.program.title}: fold {i + 1}")
            else:
                images.append(np.full_like(res.frames[-1], 255))
                titles.append("")
    sheet = image_sheet(images, titles, columns=width)
    save_png(path, sheet)
    return results, sheet
