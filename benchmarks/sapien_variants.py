"""The named settings of the physical backend that the SAPIEN benchmarks compare, one table for both
(``sapien_cloth_speed.py``: seconds per fold; ``sapien_goal_repeatability.py``: goal repeatability),
so that a variant's name means the same settings in every table of ``docs/log.md``.

Each entry: name -> (what changes, ``ClothConfig`` overrides, env overrides). ``default`` is the
defaults. The plain variants change ``fine`` (1.67 ms x 3 VBD iterations throughout, self-contact
detected before and after the solver's initialisation), the reference they were measured against;
``fast`` is ``fine`` with the two faster schedules, which are the defaults; the variants named
``fast+...`` change ``fast`` instead.
"""

from __future__ import annotations

_OLD_STEPS = {"substep": 1 / 300, "substeps_per_frame": 10, "iterations": 4, "free_substeps_per_frame": 10,
              "free_iterations": 4}
_DETECT_ONCE = {"self_contact_detection": "pre_init", "free_self_contact_detection": "pre_init"}
_FREE_COARSE = {"free_substeps_per_frame": 10, "free_iterations": 4}
_FAST = {**_DETECT_ONCE, **_FREE_COARSE}

_FINE = {"free_substeps_per_frame": 20, "free_iterations": 3, "self_contact_detection": "pre_post_init",
         "free_self_contact_detection": "pre_post_init"}

_CHANGES: dict[str, tuple[str, dict, dict]] = {
    # cloth steps
    "sub3.3_it4": ("3.33 ms substeps with 4 VBD iterations throughout",
                   _OLD_STEPS, {}),
    "it2": ("2 VBD iterations (default 3)", {"iterations": 2, "free_iterations": 2}, {}),
    "free3.3_it4": ("frames with nothing held (the fall after the release, the settle) at 3.33 ms with 4 "
                    "iterations (fine: like held ones, 1.67 ms x 3)", _FREE_COARSE, {}),
    "free3.3_it3": ("frames with nothing held at 3.33 ms with 3 iterations",
                    {"free_substeps_per_frame": 10, "free_iterations": 3}, {}),
    "detect_once": ("self-contact detected once per substep, before the solver's initialisation (fine: "
                    "before and after)", _DETECT_ONCE, {}),
    "held_detect_once": ("self-contact detected once per substep while the fingers hold the towel",
                         {"self_contact_detection": "pre_init"}, {}),
    "fast": ("both faster schedules: self-contact detected once per substep, frames with nothing held at "
             "3.33 ms x 4", _FAST, {}),
    "gap3.75": ("self-contact detected 3.75 mm beyond the contact distance (default 1.25 mm)",
                {"self_contact_gap": 0.00375}, {}),
    "sub3.3_it4_gap3.75": ("3.33 ms x 4 with self-contact detected 3.75 mm beyond the contact distance (a "
                           "larger motion budget per detection)", {**_OLD_STEPS, "self_contact_gap": 0.00375}, {}),
    "grid9": ("9x9 + cell centres (145 particles, default 11x11: 221)", {"particles_per_side": 9}, {}),
    "grid9_grasp2.2": ("9x9 + cell centres, grasp radius 2.2 cm", {"particles_per_side": 9}, {"grasp_radius": 0.022}),
    "grid15": ("15x15 + cell centres", {"particles_per_side": 15}, {}),
    "grid19": ("19x19 + cell centres", {"particles_per_side": 19}, {}),
    # settle
    "fixed_settle": ("fixed 1 s settle", {"settle_min": 1.0, "settle_max": 1.0}, {}),
    "settle1": ("settle for up to 1 s (default 0.3 s)", {"settle_max": 1.0}, {}),
    # motion and grasp
    "move0.7": ("faster carries: 0.7 s per 13 cm (default 0.9)", {}, {"move_time": 0.7}),
    "move0.8": ("faster carries: 0.8 s per 13 cm", {}, {"move_time": 0.8}),
    "move1.3": ("slower carries: 1.3 s per 13 cm", {}, {"move_time": 1.3}),
    "detect_once_move0.8": ("detect_once and move0.8", _DETECT_ONCE, {"move_time": 0.8}),
    "lift0.5": ("carry height 0.5 x distance, a half circle about the crease (default 0.4)", {}, {"lift_ratio": 0.5}),
    "grasp2.2": ("grasp radius 2.2 cm (default 1.6)", {}, {"grasp_radius": 0.022}),
    # material and contact
    "table_mu6": ("table friction parameter 6 (default 2.5)", {"table_mu": 6.0}, {}),
    "self_mu1": ("cloth-on-cloth friction 1.0 (default 0.4), table friction kept", {"self_mu": 1.0, "table_mu": 1.0}, {}),
    "self_mu0.8": ("cloth-on-cloth friction 0.8 (default 0.4), table friction kept", {"self_mu": 0.8, "table_mu": 1.25}, {}),
    "bend1": ("bending stiffness 1 (default 5)", {"bend_ke": 1.0}, {}),
    "table_ke1e6": ("table contact stiffness 1e6 (default 1e5)", {"table_ke": 1.0e6}, {}),
    "contact_ke1e5": ("particle contact stiffness 1e5 (default 1e4)", {"contact_ke": 1.0e5}, {}),
}

# changes of ``fast`` (the defaults' schedules)
_ON_FAST: dict[str, tuple[str, dict, dict]] = {
    "fast+move1.3": ("slower carries: 1.3 s per 13 cm (default 0.9)", {}, {"move_time": 1.3}),
    "fast+lift0.3": ("carry height 0.3 x distance (default 0.4)", {}, {"lift_ratio": 0.3}),
    "fast+lift0.25": ("carry height 0.25 x distance (default 0.4)", {}, {"lift_ratio": 0.25}),
    "fast+grasp2.3": ("grasp radius 2.3 cm (default 1.6)", {}, {"grasp_radius": 0.023}),
    "fast+grasp2.6": ("grasp radius 2.6 cm (default 1.6)", {}, {"grasp_radius": 0.026}),
}

VARIANTS: dict[str, tuple[str, dict, dict]] = {
    "default": ("defaults (11x11 + cell centres, 1.67 ms x 3 while held, 3.33 ms x 4 free, self-contact detected "
                "once per substep, settle on p98 speed)", {}, {}),
    "fine": ("1.67 ms x 3 throughout, self-contact detected twice per substep (the reference)",
             _FINE, {}),
    **{name: (change, {**_FINE, **cloth}, env) for name, (change, cloth, env) in _CHANGES.items()},
    **{name: (change, {**_FINE, **_FAST, **cloth}, env) for name, (change, cloth, env) in _ON_FAST.items()},
}
