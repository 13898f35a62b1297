"""Device mesh, parameter / state / batch shardings, multi-host set-up, dry-run tables.

Mesh: three named axes, always present (size 1 when unused, which costs nothing):

- ``data``   pure data parallelism (parameters replicated along it),
- ``fsdp``   data parallelism whose parameters and optimizer state are sharded along it (ZeRO-3),
- ``tensor`` optional model parallelism for rules that name it.

The batch is sharded over ``("data", "fsdp")`` on its leading axis and replicated along ``tensor``.

Parameter shardings come from ordered rules ``(regex, spec)``; the first rule whose regex
fullmatches the '/'-joined parameter path wins. A spec is

- ``"fsdp"``: automatic FSDP (the default for unmatched parameters): an array of at least
  ``fsdp_min_bytes`` is sharded along ``fsdp`` on its largest dimension divisible by the ``fsdp``
  size; smaller arrays are replicated (openpi's rule: sharding tiny arrays buys nothing and costs
  collectives);
- ``"replicate"``;
- a tuple of logical axis names, one per dimension (``None`` = not sharded), mapped to mesh axes
  by ``logical_axis_rules``. One entry may be ``"..."``: the dimensions it stands for are candidates
  for automatic FSDP. ``("layers", "...")`` is the usual rule for parameters stacked by ``nn.scan``:
  the layer axis is never sharded (a scan slices one layer per iteration; a sharded layer axis would
  turn every iteration into a gather of the whole stack) and the rest is FSDP-sharded as usual.

Optimizer-state and EMA leaves inherit the sharding of the parameter they mirror (matched by path
suffix and shape); scalars (counts, the step, the rng) are replicated.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import re
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import numpy as np
from jax.experimental import mesh_utils
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from falcon_jax.train import paths as paths_lib
from falcon_jax.tree import FromDict, check_keys

log = logging.getLogger("falcon_jax.train")

MESH_AXES = ("data", "fsdp", "tensor")
BATCH_AXES = ("data", "fsdp")
AUTO = "..."
LAYERS = "layers"

# Logical axis -> mesh axis (None = replicated). Model families extend this through config.
DEFAULT_LOGICAL_AXIS_RULES = (
    (LAYERS, None),
    ("batch", BATCH_AXES),
    ("embed", "fsdp"),
    ("vocab", "tensor"),
    ("heads", "tensor"),
    ("mlp", "tensor"),
)


@dataclasses.dataclass(frozen=True)
class MeshConfig:
    """Sizes of the mesh axes; at most one may be -1 ("all remaining devices").

    ``data`` left unset (``None``) means -1 unless another axis is -1, then 1: ``{"fsdp": -1}`` is
    pure FSDP over all devices, ``{}`` pure data parallelism.
    """

    data: int | None = None
    fsdp: int = 1
    tensor: int = 1

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> MeshConfig:
        unknown = sorted(set(d) - set(MESH_AXES))
        if unknown:
            raise ValueError(
                f"MeshConfig.from_dict: unknown mesh axes {unknown}; expected a subset of {list(MESH_AXES)}"
            )
        return cls(**{k: None if v is None else int(v) for k, v in d.items()})

    def resolve(self, num_devices: int) -> tuple[int, int, int]:
        data = self.data
        if data is None:
            data = 1 if -1 in (self.fsdp, self.tensor) else -1
        sizes = [data, self.fsdp, self.tensor]
        for name, s in zip(MESH_AXES, sizes):
            if s != -1 and s < 1:
                raise ValueError(f"MeshConfig.{name}: expected -1 or a size >= 1, got {s}")
        if sizes.count(-1) > 1:
            raise ValueError(
                f"MeshConfig: at most one axis may be -1, got {dict(zip(MESH_AXES, sizes))}"
            )
        known = math.prod(s for s in sizes if s != -1)
        if -1 in sizes:
            if num_devices % known:
                raise ValueError(
                    f"MeshConfig {dict(zip(MESH_AXES, sizes))}: {num_devices} devices are not divisible by "
                    f"the fixed axes' product {known}"
                )
            sizes[sizes.index(-1)] = num_devices // known
        if math.prod(sizes) != num_devices:
            raise ValueError(
                f"MeshConfig {dict(zip(MESH_AXES, sizes))}: the axes multiply to {math.prod(sizes)} but "
                f"{num_devices} devices are available"
            )
        return tuple(sizes)


def make_mesh(
    config: MeshConfig | Mapping[str, int] | None = None, devices: Sequence | None = None
) -> Mesh:
    """A ``(data, fsdp, tensor)`` mesh over ``devices`` (default: all devices of all processes).

    Axis types are ``Auto`` (GSPMD propagation, the semantics the train step is written for) on
    every jax version, whatever ``jax.make_mesh``'s default.
    """
    if config is None:
        config = MeshConfig()
    elif not isinstance(config, MeshConfig):
        config = MeshConfig.from_dict(dict(config))
    devices = list(jax.devices() if devices is None else devices)
    shape = config.resolve(len(devices))
    # mesh_utils knows the physical topology of TPU slices / GPU hosts, so that the innermost axes
    # (tensor, then fsdp) map onto the fastest links. It refuses some device subsets (e.g. a few
    # GPUs of a host); a plain reshape is then the honest fallback.
    try:
        device_array = mesh_utils.create_device_mesh(shape, devices)
    except (ValueError, NotImplementedError, AssertionError) as e:
        log.warning(
            "mesh_utils.create_device_mesh(%s) failed (%s); using the devices in order", shape, e
        )
        device_array = np.asarray(devices, dtype=object).reshape(shape)
    auto = (jax.sharding.AxisType.Auto,) * len(MESH_AXES)
    return Mesh(device_array, MESH_AXES, axis_types=auto)


RuleSpec = str | tuple


@dataclasses.dataclass(frozen=True)
class ShardingConfig(FromDict):
    """Parameter sharding rules (see the module docstring).

    Attributes:
      rules: ordered ``(regex, spec)``; first fullmatch wins; unmatched parameters use "fsdp".
      scanned: regexes of parameters stacked by ``nn.scan`` (a model family lists its scanned
        subtrees, e.g. ``r".*/aa_layers/.*"``). Under the automatic "fsdp" spec their leading axis
        is the ``layers`` axis, never sharded; an explicit tuple spec in ``rules`` takes precedence.
      logical_axis_rules: logical axis name -> mesh axis name, tuple of names, or None.
      fsdp_min_bytes: arrays smaller than this are never FSDP-sharded automatically.
    """

    rules: tuple = ()
    scanned: tuple = ()
    logical_axis_rules: tuple = DEFAULT_LOGICAL_AXIS_RULES
    fsdp_min_bytes: int = 4 * 2**20

    def __post_init__(self):
        rules = []
        for i, rule in enumerate(self.rules):
            if len(rule) != 2:
                raise ValueError(
                    f"ShardingConfig.rules[{i}]: expected a (regex, spec) pair, got {rule!r}"
                )
            regex, spec = rule
            try:
                re.compile(regex)
            except re.error as e:
                raise ValueError(
                    f"ShardingConfig.rules[{i}]: invalid regex {regex!r}: {e}"
                ) from None
            if isinstance(spec, str):
                if spec not in ("fsdp", "replicate"):
                    raise ValueError(
                        f"ShardingConfig.rules[{i}] {regex!r}: spec must be 'fsdp', 'replicate' or a tuple of "
                        f"logical axis names, got {spec!r}"
                    )
            else:
                spec = tuple(
                    None if s is None else (AUTO if s is Ellipsis else str(s)) for s in spec
                )
                if spec.count(AUTO) > 1:
                    raise ValueError(
                        f"ShardingConfig.rules[{i}] {regex!r}: at most one '...' per spec, got {spec}"
                    )
            rules.append((regex, spec))
        logical = {}
        for i, rule in enumerate(self.logical_axis_rules):
            if len(rule) != 2:
                raise ValueError(
                    f"ShardingConfig.logical_axis_rules[{i}]: expected a (name, mesh axes) pair, got {rule!r}"
                )
            name, axes = rule
            axes = _as_axes(axes)
            for a in axes:
                if a not in MESH_AXES:
                    raise ValueError(
                        f"ShardingConfig.logical_axis_rules[{i}] {name!r}: unknown mesh axis {a!r}; "
                        f"mesh axes are {list(MESH_AXES)}"
                    )
            logical[str(name)] = axes
        for i, regex in enumerate(self.scanned):
            try:
                re.compile(regex)
            except (re.error, TypeError) as e:
                raise ValueError(
                    f"ShardingConfig.scanned[{i}]: invalid regex {regex!r}: {e}"
                ) from None
        object.__setattr__(self, "rules", tuple(rules))
        object.__setattr__(self, "scanned", tuple(self.scanned))
        object.__setattr__(self, "logical_axis_rules", tuple(logical.items()))


def _as_axes(axes: Any) -> tuple[str, ...]:
    if axes is None:
        return ()
    if isinstance(axes, str):
        return (axes,)
    return tuple(axes)


def _spec_entry(axes: tuple[str, ...]):
    if not axes:
        return None
    return axes[0] if len(axes) == 1 else axes


def partition_spec(
    path: str,
    shape: Sequence[int],
    dtype: Any,
    mesh_shape: Mapping[str, int],
    config: ShardingConfig,
) -> P:
    """The ``PartitionSpec`` of one parameter (the rule engine behind :func:`param_shardings`)."""
    shape = tuple(int(s) for s in shape)
    spec: RuleSpec = "fsdp"
    for regex, rule_spec in config.rules:
        if re.fullmatch(regex, path):
            spec = rule_spec
            break
    if spec == "replicate":
        return P(*([None] * len(shape)))
    if spec == "fsdp" and shape and any(re.fullmatch(rx, path) for rx in config.scanned):
        spec = (LAYERS, AUTO)

    logical = dict(config.logical_axis_rules)
    assigned: list[tuple[str, ...]] = [()] * len(shape)
    auto_dims = list(range(len(shape)))
    if spec != "fsdp":
        if AUTO in spec:
            i = spec.index(AUTO)
            n_auto = len(shape) - (len(spec) - 1)
            if n_auto < 0:
                raise ValueError(
                    f"parameter {path!r} of shape {shape}: sharding spec {spec} has more entries than dimensions"
                )
            names = list(spec[:i]) + [AUTO] * n_auto + list(spec[i + 1 :])
        else:
            if len(spec) != len(shape):
                raise ValueError(
                    f"parameter {path!r}: sharding spec {spec} has {len(spec)} entries but the parameter has "
                    f"shape {shape}"
                )
            names = list(spec)
        auto_dims = [d for d, n in enumerate(names) if n == AUTO]
        for d, name in enumerate(names):
            if name in (None, AUTO):
                continue
            if name not in logical:
                raise ValueError(
                    f"parameter {path!r}: logical axis {name!r} has no entry in logical_axis_rules "
                    f"{sorted(logical)}"
                )
            axes = logical[name]
            size = math.prod(mesh_shape[a] for a in axes)
            if shape[d] % size:
                raise ValueError(
                    f"parameter {path!r} of shape {shape}: dimension {d} ({name!r}, size {shape[d]}) is not "
                    f"divisible by mesh axes {axes} of size {size}"
                )
            assigned[d] = axes
    used = [a for axes in assigned for a in axes]
    if len(set(used)) != len(used):
        raise ValueError(f"parameter {path!r}: mesh axes {used} used by more than one dimension")

    fsdp = mesh_shape.get("fsdp", 1)
    nbytes = math.prod(shape) * np.dtype(dtype).itemsize
    if auto_dims and fsdp > 1 and "fsdp" not in used and nbytes >= config.fsdp_min_bytes:
        # Largest dimension first; ties go to the earlier dimension.
        for d in sorted(auto_dims, key=lambda d: (-shape[d], d)):
            if shape[d] % fsdp == 0:
                assigned[d] = ("fsdp",)
                break
    return P(*[_spec_entry(a) for a in assigned])


def param_partition_specs(
    abstract_params: Any, mesh_shape: Mapping[str, int], config: ShardingConfig
) -> Any:
    """``PartitionSpec`` per parameter, for a tree of arrays or ``ShapeDtypeStruct``s."""
    return paths_lib.map_with_paths(
        lambda path, x: partition_spec(path, x.shape, x.dtype, mesh_shape, config), abstract_params
    )


def param_shardings(abstract_params: Any, mesh: Mesh, config: ShardingConfig | None = None) -> Any:
    """``NamedSharding`` per parameter (never allocates: works on ``jax.eval_shape`` output)."""
    config = config or ShardingConfig()
    specs = param_partition_specs(abstract_params, dict(mesh.shape), config)
    return jax.tree.map(lambda s: NamedSharding(mesh, s), specs)


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def shardings_like(tree: Any, reference: Any, reference_shardings: Any, mesh: Mesh) -> Any:
    """Shardings for ``tree`` (e.g. an optimizer state) by mirroring ``reference`` (the params).

    A leaf whose path ends with a reference leaf's path and has its shape gets that leaf's
    sharding (Adam's ``mu``/``nu``, EMA copies); everything else is replicated.
    """
    by_suffix = {}
    for (path, ref), (_, sharding) in zip(
        paths_lib.leaves_with_paths(reference), paths_lib.leaves_with_paths(reference_shardings)
    ):
        by_suffix[tuple(path.split("/"))] = (tuple(ref.shape), sharding)
    repl = replicated(mesh)

    def pick(path: str, leaf: Any):
        keys = tuple(path.split("/")) if path else ()
        shape = tuple(getattr(leaf, "shape", ()))
        for i in range(len(keys)):
            hit = by_suffix.get(keys[i:])
            if hit is not None and hit[0] == shape:
                return hit[1]
        return repl

    return paths_lib.map_with_paths(pick, tree)


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (batch) axis over ``("data", "fsdp")``, everything else replicated."""
    return NamedSharding(mesh, P(BATCH_AXES))


def batch_shard_count(mesh: Mesh) -> int:
    return math.prod(mesh.shape[a] for a in BATCH_AXES)


def local_batch_shard_count(mesh: Mesh) -> int:
    """How many distinct batch shards the devices of this process hold (its rows are split so)."""
    fsdp = mesh.shape["fsdp"]
    shards = set()
    for idx in np.ndindex(mesh.devices.shape):
        if mesh.devices[idx].process_index == jax.process_index():
            shards.add(idx[0] * fsdp + idx[1])  # axes are (data, fsdp, tensor)
    return len(shards)


def make_global_batch(local_batch: Mapping[str, Any], mesh: Mesh) -> dict:
    """Host-local numpy batch (this process's rows) -> global ``jax.Array``s sharded on the batch axis.

    Every process passes its own ``B_local`` rows (its data shard); the global batch has
    ``B_local * (number of processes spanned by the batch axes)`` rows. Uses
    ``jax.make_array_from_process_local_data``, so the same code runs on one device, many local
    devices and many hosts.

    Raises:
      ValueError: leaves with different leading sizes, a scalar leaf, or a local batch not
        divisible by the number of local batch shards.
    """
    sharding = batch_sharding(mesh)
    sizes = {}
    for path, x in paths_lib.leaves_with_paths(local_batch):
        if np.ndim(x) == 0:
            raise ValueError(f"batch[{path!r}]: expected a leading batch axis, got a scalar")
        sizes[path] = np.shape(x)[0]
    if len(set(sizes.values())) > 1:
        raise ValueError(f"batch: leaves disagree on the batch size: {sizes}")
    local_rows = next(iter(sizes.values()))
    local_shards = local_batch_shard_count(mesh)
    if local_rows % local_shards:
        raise ValueError(
            f"batch: the per-process batch size {local_rows} is not divisible by the {local_shards} batch "
            f"shards on this process (mesh {dict(mesh.shape)}; batch axes {BATCH_AXES})"
        )
    return jax.tree.map(
        lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), dict(local_batch)
    )


def describe_shardings(tree: Any, shardings: Any, *, title: str = "", print_fn=print) -> str:
    """A table of path, shape, dtype, partition spec and bytes per device, plus totals.

    Never allocates: ``tree`` may hold ``jax.ShapeDtypeStruct``s (``jax.eval_shape`` output), e.g.
    for a ``--dry_run`` of a model far larger than the machine.

    Returns:
      The table as text (also passed to ``print_fn`` unless it is ``None``).
    """
    rows = []
    total_global = total_device = 0
    for (path, x), (_, sharding) in zip(
        paths_lib.leaves_with_paths(tree), paths_lib.leaves_with_paths(shardings)
    ):
        shape = tuple(x.shape)
        itemsize = np.dtype(x.dtype).itemsize
        per_device = math.prod(sharding.shard_shape(shape)) * itemsize
        global_bytes = math.prod(shape) * itemsize
        total_global += global_bytes
        total_device += per_device
        spec = getattr(sharding, "spec", None)
        spec_text = (
            "replicated" if spec is None or all(s is None for s in spec) else str(tuple(spec))
        )
        rows.append(
            (
                path or "<root>",
                str(shape),
                str(np.dtype(x.dtype)),
                spec_text,
                _fmt_bytes(per_device),
            )
        )
    header = ("path", "shape", "dtype", "spec", "bytes/device")
    widths = [max(len(r[i]) for r in rows + [header]) for i in range(len(header))]
    line = lambda r: "  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip()
    text = []
    if title:
        text.append(title)
    text.append(line(header))
    text.append(line(tuple("-" * w for w in widths)))
    text.extend(line(r) for r in rows)
    text.append(
        f"total: {len(rows)} arrays, {_fmt_bytes(total_global)} global, {_fmt_bytes(total_device)} per device"
    )
    out = "\n".join(text)
    if print_fn is not None:
        print_fn(out)
    return out


def _fmt_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.2f} {unit}"
        n /= 1024
    raise AssertionError


def _launched_as_cluster() -> bool:
    env = os.environ
    if env.get("JAX_COORDINATOR_ADDRESS"):
        return True
    for size_var in ("SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE"):
        if env.get(size_var, "1").isdigit() and int(env.get(size_var, "1")) > 1:
            return True
    # A multi-host TPU slice lists its workers.
    return "," in env.get("TPU_WORKER_HOSTNAMES", "")


def maybe_initialize_distributed(config: Mapping[str, Any] | None = None) -> bool:
    """Calls ``jax.distributed.initialize`` when the job is multi-process; must run before any
    other JAX call.

    ``config`` (e.g. ``config.distributed``) may hold ``enabled`` (True / False / "auto", default
    "auto"), ``coordinator_address``, ``num_processes``, ``process_id``, ``local_device_ids``.
    With "auto", initialisation happens when a coordinator address is configured or the
    environment looks like a multi-process launch (``JAX_COORDINATOR_ADDRESS``, more than one SLURM
    or Open MPI task, a multi-host TPU slice); jax then auto-detects the missing values.

    Returns:
      Whether ``jax.distributed.initialize`` was called.
    """
    config = dict(config or {})
    check_keys(
        config,
        ("enabled", "coordinator_address", "num_processes", "process_id", "local_device_ids"),
        "distributed config",
    )
    enabled = config.pop("enabled", "auto")
    if enabled not in (True, False, "auto"):
        raise ValueError(
            f"distributed config 'enabled': expected True, False or 'auto', got {enabled!r}"
        )
    if enabled is False:
        return False
    if enabled == "auto":
        wanted = config.get("coordinator_address") or _launched_as_cluster()
        if not wanted:
            return False
    kwargs = {k: v for k, v in config.items() if v is not None}
    jax.distributed.initialize(**kwargs)
    return True
