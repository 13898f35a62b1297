"""Named dataset mixtures (OXE-style): ``name → [(dataset, weight), ...]``.

The weights are the published sampling weights of OpenVLA's ``oxe/mixtures.py`` (which FALCON's
OXE pre-training uses through RoboVLMs). As there, a weight is multiplied by the dataset's number
of transitions when ``balance_weights`` is on (the OpenVLA default), so ``1.0`` means "sample in
proportion to size".
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from falcon_jax.data.errors import DataValidationError

_MAGIC_SOUP = [
    ("fractal20220817_data", 0.54087122203),
    ("kuka", 0.8341046294),
    ("bridge_orig", 1.0),
    ("taco_play", 2.0),
    ("jaco_play", 1.0),
    ("berkeley_cable_routing", 1.0),
    ("roboturk", 2.0),
    ("viola", 2.0),
    ("berkeley_autolab_ur5", 2.0),
    ("toto", 1.0),
    ("language_table", 0.1),
    ("stanford_hydra_dataset_converted_externally_to_rlds", 2.0),
    ("austin_buds_dataset_converted_externally_to_rlds", 1.0),
    ("nyu_franka_play_dataset_converted_externally_to_rlds", 3.0),
    ("furniture_bench_dataset_converted_externally_to_rlds", 0.1),
    ("ucsd_kitchen_dataset_converted_externally_to_rlds", 2.0),
    ("austin_sailor_dataset_converted_externally_to_rlds", 1.0),
    ("austin_sirius_dataset_converted_externally_to_rlds", 1.0),
    ("dlr_edan_shared_control_converted_externally_to_rlds", 1.0),
    ("iamlab_cmu_pickup_insert_converted_externally_to_rlds", 1.0),
    ("utaustin_mutex", 1.0),
    ("berkeley_fanuc_manipulation", 2.0),
    ("cmu_stretch", 1.0),
]

NAMED_MIXES: dict[str, list[tuple[str, float]]] = {
    "bridge": [("bridge_orig", 1.0)],
    "rt_1": [("fractal20220817_data", 1.0)],
    "bridge_rt_1": [("bridge_orig", 1.0), ("fractal20220817_data", 1.0)],
    "rtx": [
        ("fractal20220817_data", 0.54087122203),
        ("kuka", 0.8341046294),
        ("bridge_orig", 1.0),
        ("taco_play", 2.0),
        ("jaco_play", 2.0),
        ("berkeley_cable_routing", 3.0),
        ("roboturk", 1.0),
        ("viola", 2.0),
        ("berkeley_autolab_ur5", 1.0),
        ("toto", 1.0),
    ],
    "oxe_magic_soup": _MAGIC_SOUP,
    "oxe_magic_soup_plus": _MAGIC_SOUP
    + [
        ("bc_z", 0.2),
        ("fmb_dataset", 1.0),
        ("dobbe", 0.2),
        ("droid", 0.06),
    ],
    "oxe_magic_soup_plus_minus": [
        (n, 1.0 if n == "fractal20220817_data" else w)
        for n, w in _MAGIC_SOUP
        if n != "language_table"
    ]
    + [
        ("bc_z", 0.2),
        ("fmb_dataset", 1.0),
        ("dobbe", 0.2),
    ],
}


def resolve_mix(
    mix: str | Sequence[tuple[str, float]] | Sequence[Mapping],
) -> list[tuple[str, float]]:
    """A mix name or an explicit ``[(name, weight)]`` list → a de-duplicated list.

    Duplicate names are an error (OpenVLA silently keeps the first; a duplicate is always a
    config mistake). Weights must be positive.
    """
    if isinstance(mix, str):
        if mix not in NAMED_MIXES:
            raise DataValidationError(
                f"data mix {mix!r} unknown; known mixes: {sorted(NAMED_MIXES)}"
            )
        entries = NAMED_MIXES[mix]
    else:
        entries = [
            (e["name"], float(e.get("weight", 1.0)))
            if isinstance(e, Mapping)
            else (e[0], float(e[1]))
            for e in mix
        ]
    seen: set[str] = set()
    out = []
    for name, weight in entries:
        if name in seen:
            raise DataValidationError(f"data mix lists dataset {name!r} twice")
        if not weight > 0:
            raise DataValidationError(f"data mix weight of {name!r} must be > 0, got {weight}")
        seen.add(name)
        out.append((name, float(weight)))
    return out
