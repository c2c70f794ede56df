"""The fit configuration, and reading the reference's ``fit_smplx.yaml``.

:class:`FitConfig` is a plain dataclass holding the SMPLify-X schedule (REFERENCE.md §6): one
list entry per stage for every weight, the camera, the hand PCA, the collision switch and the
solver limits. :func:`load_config` reads a YAML file with the reference's key names (smplify-x's
``cfg_files/fit_smplx.yaml`` works as is). The fitting engine converts the config into its own
traced pytree; nothing here touches JAX.

YAML quirks handled: PyYAML reads ``1e-9`` and ``4.04e2`` (no sign in the exponent) as strings,
so every number is coerced; jaw weights are one ``"x,y,z"`` string (or list) per stage; part
pairs are ``"9,16"`` strings. Unknown keys are warned about once and ignored; keys that only
configure the reference's PyTorch runtime (``use_cuda``, ``float_dtype``, …) are accepted
silently.
"""

from __future__ import annotations

import dataclasses
import pathlib
import warnings
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "ConfigError",
    "FitConfig",
    "RUN_KEYS",
    "load_config",
    "config_from_dict",
]


class ConfigError(ValueError):
    """A configuration file or value is invalid; the message names the file and the key."""


def _stage(*values: float) -> list[float]:
    return list(values)


@dataclass
class FitConfig:
    """Everything that defines a SMPLify-X fit, with the reference's defaults (§6).

    Per-stage weights are lists of equal length (the number of stages, 5 by default). The
    jaw weights are one ``(x, y, z)`` triple per stage. Weights are the λ of the paper, used
    squared or linearly as REFERENCE.md §6 says — the engine decides, this is only data.
    """

    # Stage weights (one entry per stage).
    data_weights: list[float] = field(default_factory=lambda: _stage(1, 1, 1, 1, 1))
    body_pose_prior_weights: list[float] = field(
        default_factory=lambda: _stage(404.0, 404.0, 57.4, 4.78, 4.78)
    )
    shape_weights: list[float] = field(default_factory=lambda: _stage(100.0, 50.0, 10.0, 5.0, 5.0))
    expr_weights: list[float] = field(default_factory=lambda: _stage(100.0, 50.0, 10.0, 5.0, 5.0))
    hand_pose_prior_weights: list[float] = field(
        default_factory=lambda: _stage(404.0, 404.0, 57.4, 4.78, 4.78)
    )
    jaw_pose_prior_weights: list[tuple[float, float, float]] = field(
        default_factory=lambda: [
            (4040.0, 40400.0, 40400.0),
            (4040.0, 40400.0, 40400.0),
            (574.0, 5740.0, 5740.0),
            (47.8, 478.0, 478.0),
            (47.8, 478.0, 478.0),
        ]
    )
    hand_joints_weights: list[float] = field(default_factory=lambda: _stage(0, 0, 0, 0.1, 2.0))
    face_joints_weights: list[float] = field(default_factory=lambda: _stage(0, 0, 0, 0, 2.0))
    coll_loss_weights: list[float] = field(default_factory=lambda: _stage(0, 0, 0, 0.01, 1.0))
    # Camera and data term.
    focal_length: float = 5000.0
    rho: float = 100.0
    depth_loss_weight: float = 100.0
    side_view_thsh: float = 25.0
    joints_to_ign: list[int] = field(default_factory=lambda: [1, 9, 12])
    init_joints_idxs: list[int] = field(default_factory=lambda: [9, 12, 2, 5])
    use_joints_conf: bool = True
    # Model.
    num_betas: int = 10
    num_expression_coeffs: int = 10
    use_pca: bool = True
    num_pca_comps: int = 12
    flat_hand_mean: bool = False
    use_hands: bool = True
    use_face: bool = True
    use_face_contour: bool = False
    # Priors.
    use_vposer: bool = True
    body_prior_type: str = "l2"
    num_gaussians: int = 8
    # Collisions (supp. §2).
    interpenetration: bool = True
    df_cone_height: float = 1e-4
    penalize_outside: bool = True
    max_collisions: int = 128
    ign_part_pairs: list[tuple[int, int]] = field(
        default_factory=lambda: [(9, 16), (9, 17), (6, 16), (6, 17), (1, 2), (12, 22)]
    )
    # Solver.
    optim_type: str = "lbfgsls"
    lr: float = 1.0
    # caps per stage (a safety net: stages stop when the loss stops changing, see ftol)
    maxiters: int = 200
    collision_maxiters: int = 60
    # collision stages: colliding pairs detected every N L-BFGS iterations (a new block)
    collision_every: int = 30
    # relative loss change over 5 iterations that ends a stage (floored at float resolution)
    ftol: float = 1e-3
    gtol: float = 1e-9
    # first stage (1-based) solved in Jacobi-scaled variables (FitOptions.precondition); 0: none
    precondition_from: int = 0
    # each stage starts L-BFGS from the curvature pairs of the one before (FitOptions.carry_memory)
    carry_memory: bool = True
    # a row starts its next stage without collision as soon as it has met its tolerance,
    # instead of waiting for the other hypotheses (FitOptions.pipeline_stages)
    pipeline_stages: bool = True
    # Multi-hypothesis search (starting points per person, kept after the first stage).
    hypotheses: int = 8
    hypotheses_keep: int = 2
    # Batching.
    batch_size: int = 8
    # Video (``jsmplx fit --sequence``, jsmplx.sequence): temporal weights (λ, squared in the
    # objective) and the window solver; defaults chosen by benchmarks/sequence.py.
    temporal_joint_velocity: float = 0.0
    temporal_joint_acceleration: float = 300.0
    temporal_pose_velocity: float = 10.0
    temporal_transl_acceleration: float = 300.0
    sequence_window: int = 16
    sequence_stride: int = 12
    sequence_init_iters: int = 30
    sequence_init_hypotheses: int = 4
    sequence_iters: int = 60
    sequence_max_gap: int = 15
    sequence_frame_rate: float = 30.0

    @property
    def num_stages(self) -> int:
        """Number of optimisation stages (length of every per-stage list)."""
        return len(self.body_pose_prior_weights)

    def validate(self, source: str = "config") -> FitConfig:
        """Check lengths and ranges; raises :class:`ConfigError` naming ``source``. Returns
        ``self``."""
        n = self.num_stages
        if n < 1:
            raise ConfigError(f"{source}: body_pose_prior_weights is empty")
        for f in _STAGE_FIELDS:
            m = len(getattr(self, f))
            if m != n:
                raise ConfigError(f"{source}: {f} has {m} stages, body_pose_prior_weights has {n}")
        if not self.focal_length > 0:
            raise ConfigError(f"{source}: focal_length must be > 0, got {self.focal_length}")
        if self.batch_size < 1:
            raise ConfigError(f"{source}: batch_size must be >= 1, got {self.batch_size}")
        if not 1 <= self.num_pca_comps <= 45:
            raise ConfigError(f"{source}: num_pca_comps must be in 1..45, got {self.num_pca_comps}")
        if self.maxiters < 1:
            raise ConfigError(f"{source}: maxiters must be >= 1, got {self.maxiters}")
        if self.collision_maxiters < 1 or self.collision_every < 1:
            raise ConfigError(
                f"{source}: collision_maxiters and collision_every must be >= 1, got "
                f"{self.collision_maxiters} / {self.collision_every}"
            )
        if not 1 <= self.sequence_stride <= self.sequence_window or self.sequence_window < 3:
            raise ConfigError(
                f"{source}: sequence_window must be >= 3 and sequence_stride in 1..window, "
                f"got {self.sequence_window} / {self.sequence_stride}"
            )
        if not 0 <= self.precondition_from <= n:
            raise ConfigError(f"{source}: precondition_from must be in 0..{n} (0: off), got "
                              f"{self.precondition_from}")  # fmt: skip
        if not 1 <= self.hypotheses <= 16:
            raise ConfigError(f"{source}: hypotheses must be in 1..16, got {self.hypotheses}")
        if self.hypotheses_keep < 1:
            raise ConfigError(f"{source}: hypotheses_keep must be >= 1, got {self.hypotheses_keep}")
        if not 1 <= self.sequence_init_hypotheses <= 16:
            raise ConfigError(f"{source}: sequence_init_hypotheses must be in 1..16, got "
                              f"{self.sequence_init_hypotheses}")  # fmt: skip
        return self

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict of all fields (tuples become lists)."""
        return dataclasses.asdict(self)


_STAGE_FIELDS = (
    "data_weights",
    "body_pose_prior_weights",
    "shape_weights",
    "expr_weights",
    "hand_pose_prior_weights",
    "jaw_pose_prior_weights",
    "hand_joints_weights",
    "face_joints_weights",
    "coll_loss_weights",
)

RUN_KEYS = (
    "data_folder",
    "output_folder",
    "model_folder",
    "vposer_ckpt",
    "gender",
    "gender_lbl_type",
    "max_persons",
    "img_folder",
    "keyp_folder",
    "keypoint_format",
    "result_folder",
    "mesh_folder",
    "save_meshes",
)
"""YAML keys that are run options rather than fit settings; :func:`load_config` returns them
separately so the command line can use them as defaults."""

_IGNORED_KEYS = frozenset(
    {
        "dataset",
        "prior_folder",
        "model_type",
        "use_cuda",
        "float_dtype",
        "interactive",
        "visualize",
        "summary_folder",
        "left_hand_prior_type",
        "right_hand_prior_type",
        "jaw_prior_type",
        "camera_type",
        "degrees",
        "loss_type",
        "latent_dim",
        "optim_jaw",
        "optim_hands",
        "optim_expression",
        "optim_shape",
        "joints_to_increase",
        "point2plane",
        "part_segm_fn",
        "body_tri_idxs",
        "config",
    }
)
_ALIASES = {"num_expression": "num_expression_coeffs", "batch": "batch_size"}


def _num(v: Any, key: str, source: str) -> float:
    if isinstance(v, bool):
        raise ConfigError(f"{source}: {key} must be a number, got {v!r}")
    try:
        return float(v)
    except (TypeError, ValueError):
        raise ConfigError(f"{source}: {key} must be a number, got {v!r}") from None


def _bool(v: Any, key: str, source: str) -> bool:
    if isinstance(v, bool):
        return v
    if isinstance(v, (int, float)) and v in (0, 1):
        return bool(v)
    if isinstance(v, str) and v.strip().lower() in (
        "true",
        "1",
        "yes",
        "on",
        "false",
        "0",
        "no",
        "off",
    ):
        return v.strip().lower() in ("true", "1", "yes", "on")
    raise ConfigError(f"{source}: {key} must be true/false, got {v!r}")


def _num_list(v: Any, key: str, source: str) -> list[float]:
    if isinstance(v, str):
        v = [x for x in v.replace(",", " ").split()]
    if not isinstance(v, (list, tuple)):
        v = [v]
    return [_num(x, key, source) for x in v]


def _triples(v: Any, key: str, source: str) -> list[tuple[float, float, float]]:
    if not isinstance(v, (list, tuple)):
        v = [v]
    out: list[tuple[float, float, float]] = []
    for i, entry in enumerate(v):
        vals = _num_list(entry, f"{key}[{i}]", source)
        if len(vals) == 1:
            vals = vals * 3
        if len(vals) != 3:
            raise ConfigError(
                f"{source}: {key}[{i}] has {len(vals)} values, expected 3 (x, y, z) or 1"
            )
        out.append((vals[0], vals[1], vals[2]))
    return out


def _pairs(v: Any, key: str, source: str) -> list[tuple[int, int]]:
    if not isinstance(v, (list, tuple)):
        v = [v]
    out: list[tuple[int, int]] = []
    for i, entry in enumerate(v):
        vals = _num_list(entry, f"{key}[{i}]", source)
        if len(vals) != 2:
            raise ConfigError(f'{source}: {key}[{i}] must be a pair like "9,16"')
        out.append((int(vals[0]), int(vals[1])))
    return out


def config_from_dict(
    values: dict[str, Any], source: str = "config", base: FitConfig | None = None
) -> tuple[FitConfig, dict[str, Any]]:
    """A validated :class:`FitConfig` from a dict with the reference's key names.

    Returns ``(config, run_options)``: ``run_options`` holds the :data:`RUN_KEYS` found.
    Unknown keys give one ``UserWarning`` listing them all; ``None`` values keep the default.
    """
    cfg = dataclasses.replace(base) if base is not None else FitConfig()
    types = {f.name: f.type for f in dataclasses.fields(FitConfig)}
    run: dict[str, Any] = {}
    unknown: list[str] = []
    for raw_key, v in values.items():
        key = _ALIASES.get(str(raw_key), str(raw_key))
        if key in RUN_KEYS:
            run[key] = v
            continue
        if key in _IGNORED_KEYS:
            continue
        if key not in types:
            unknown.append(str(raw_key))
            continue
        if v is None:
            continue
        t = str(types[key])
        if key == "jaw_pose_prior_weights":
            val: Any = _triples(v, key, source)
        elif key == "ign_part_pairs":
            val = _pairs(v, key, source)
        elif t.startswith("list[int]"):
            val = [int(x) for x in _num_list(v, key, source)]
        elif t.startswith("list"):
            val = _num_list(v, key, source)
        elif t == "bool":
            val = _bool(v, key, source)
        elif t == "int":
            x = _num(v, key, source)
            if x != int(x):
                raise ConfigError(f"{source}: {key} must be an integer, got {v!r}")
            val = int(x)
        elif t == "float":
            val = _num(v, key, source)
        else:
            val = str(v)
        setattr(cfg, key, val)
    if unknown:
        warnings.warn(
            f"{source}: unknown keys ignored: {', '.join(sorted(unknown))}",
            UserWarning,
            stacklevel=2,
        )
    return cfg.validate(source), run


def load_config(
    path: str | pathlib.Path, base: FitConfig | None = None
) -> tuple[FitConfig, dict[str, Any]]:
    """Read a YAML fit configuration (the reference's ``fit_smplx.yaml`` keys).

    Returns ``(config, run_options)`` as :func:`config_from_dict`. Raises
    :class:`ConfigError` with a one-line message for a missing, unreadable or invalid file.
    """
    import yaml

    p = pathlib.Path(path)
    try:
        text = p.read_text("utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{p}: config file not found") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"{p}: cannot read config ({err})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{p}: invalid YAML{where}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: expected a mapping of keys, got a {type(data).__name__}")
    return config_from_dict(data, str(p), base)
