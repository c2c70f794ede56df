"""The SMPLify-X fitting engine behind the command line (:class:`jsmplx._pipeline.FitEngine`).

Builds, once per gender, the body model (the official files in ``--model-folder`` or the
embedded procedural body), the body-pose prior (a VPoser checkpoint or the shipped demo prior;
GMM / L2 when VPoser is off), the stage schedule of the configuration and the collision set-up,
then fits each fixed-size batch with :func:`jsmplx._fit.fit`.
"""

from __future__ import annotations

import pathlib
from collections.abc import Sequence

import jax
import numpy as np

from . import keypoints, openpose
from . import vposer as _vposer
from ._camera import project
from ._config import FitConfig
from ._data import Batch
from ._fit import FitOptions, fit, self_collision
from ._model import load_model
from ._objective import BodyPrior, FitProblem, make_problem, mesh_points, schedule_from_config
from ._pipeline import EngineOptions, PersonResult
from .priors import load_gmm

#: one compiled projection for the 2D joints of the results (eager jnp calls on host arrays
#: would each load a small program of their own)
_project = jax.jit(project)

__all__ = ["SMPLifyXEngine", "make_engine"]


def _model_path(options: EngineOptions) -> pathlib.Path:
    if options.model_folder is not None:
        return pathlib.Path(options.model_folder)
    from . import synthetic

    return pathlib.Path(synthetic.model_path(layout="smplx", gender=options.gender))


def _prior(
    config: FitConfig, vposer_ckpt: pathlib.Path | None, prior_folder: str | None
) -> BodyPrior:
    if config.use_vposer:
        params = _vposer.load_demo() if vposer_ckpt is None else _vposer.load(vposer_ckpt)
        return BodyPrior(kind="vposer", vposer=params)
    kind = config.body_prior_type.lower()
    if kind == "gmm":
        folder = pathlib.Path(prior_folder or ".")
        path = folder if folder.is_file() else folder / f"gmm_{config.num_gaussians:02d}.pkl"
        return BodyPrior(kind="gmm", gmm=load_gmm(path))
    if kind == "l2":
        return BodyPrior(kind="l2")
    raise ValueError(f"body_prior_type {config.body_prior_type!r}: expected gmm or l2")


class SMPLifyXEngine:
    """Fits batches of persons of one gender with one compiled program (fixed batch size)."""

    def __init__(self, options: EngineOptions, prior_folder: str | None = None) -> None:
        cfg = options.config
        self.options = options
        self.model = load_model(
            _model_path(options),
            gender=options.gender,
            num_betas=cfg.num_betas,
            num_expression_coeffs=cfg.num_expression_coeffs,
            use_pca=cfg.use_pca,
            num_pca_comps=cfg.num_pca_comps,
            flat_hand_mean=cfg.flat_hand_mean,
            use_face_contour=cfg.use_face_contour,
        )
        self.prior = _prior(cfg, options.vposer_ckpt, prior_folder)
        self.schedule = schedule_from_config(cfg)
        self.fit_options = FitOptions(
            max_iters=cfg.maxiters,
            collision_iters=min(cfg.maxiters, cfg.collision_maxiters),
            collision_every=cfg.collision_every,
            camera_iters=min(cfg.maxiters, FitOptions.camera_iters),
            use_collision=bool(cfg.interpenetration),
            flip_threshold=cfg.side_view_thsh,
            rtol=cfg.ftol,
            hypotheses=cfg.hypotheses,
            keep=min(cfg.hypotheses_keep, cfg.hypotheses),
            precondition=cfg.precondition_from - 1 if cfg.precondition_from > 0 else None,
            carry_memory=bool(cfg.carry_memory),
            pipeline_stages=bool(cfg.pipeline_stages),
        )
        collision = None
        if cfg.interpenetration:
            collision = self_collision(
                self.model,
                sigma=cfg.df_cone_height,
                penalize_outside=cfg.penalize_outside,
            )
        self.problem = make_problem(
            self.model,
            self.prior,
            rho=cfg.rho,
            depth_weight=cfg.depth_loss_weight,
            ignore_targets=tuple(cfg.joints_to_ign),
            use_hands=cfg.use_hands,
            use_face=cfg.use_face,
            collision=collision,
        )
        self.joint_map = openpose.model_joint_map(self.model.kind, self.model.use_face_contour)
        self._problems: dict[str, FitProblem] = {}

    def fit_batch(self, batch: Batch) -> Sequence[PersonResult]:
        """Fit the real slots of ``batch`` (padding is handled by :func:`jsmplx._fit.fit`)."""
        n = batch.n_valid
        cfg = self.options.config
        out, problems = self._fit_by_format(batch)
        faces = np.asarray(self.model.faces)
        results = []
        for i in range(n):
            t = out["var_transl"][i]
            center = batch.image_size[i].astype(np.float64) / 2.0
            joints_cam = out["joints"][i]
            pts = mesh_points(problems[i], joints_cam, out["vertices"][i])
            mapped = pts[np.asarray(problems[i].joint_map)]
            j2d = np.asarray(_project(mapped, cfg.focal_length, center, np.zeros(3)))
            finite = bool(np.isfinite(out["loss"][i]))
            results.append(
                PersonResult(
                    camera_rotation=np.eye(3),
                    camera_translation=t,
                    betas=out["var_betas"][i],
                    global_orient=out["var_global_orient"][i],
                    body_pose=out["var_body"][i],
                    left_hand_pose=out["var_left_hand_pose"][i],
                    right_hand_pose=out["var_right_hand_pose"][i],
                    jaw_pose=out["var_jaw_pose"][i],
                    leye_pose=out["var_leye_pose"][i],
                    reye_pose=out["var_reye_pose"][i],
                    expression=out["var_expression"][i],
                    body_pose_aa=out["body_pose"][i],
                    full_pose=out["full_pose"][i],
                    joints_3d=joints_cam - t,
                    vertices=out["vertices"][i] - t,
                    faces=faces,
                    focal_length=float(cfg.focal_length),
                    loss=[float(x) for x in out["stage_losses"][i]],
                    gender=self.model.gender,
                    joints_2d=j2d,
                    camera_center=center,
                    failed=not finite or not bool(out["valid"][i]),
                    reason=(
                        "no keypoint with positive confidence"
                        if not bool(out["valid"][i])
                        else ("" if finite else "the fit ended with a non-finite loss")
                    ),
                    extras={
                        "orientation_flipped": bool(out["flipped"][i]),
                        "body_prior": self.prior.kind,
                        "stage_steps": np.asarray(out["stage_steps"][i]),
                        "stage_capped": np.asarray(out["stage_capped"][i]),
                        "collision_overflow": bool(out["collision_overflow"][i]),
                        "hypothesis": int(out["hypothesis"][i]),
                        "hypothesis_name": out["hypothesis_names"][i],
                        "hypothesis_losses": np.asarray(out["hypothesis_losses"][i]),
                        "hypothesis_prune_losses": np.asarray(out["hypothesis_prune_losses"][i]),
                    },
                )
            )
        return results

    def problem_for(self, fmt: str) -> FitProblem:
        """The fit problem of keypoint format ``fmt``: the engine's problem with that format's
        surface keypoints fitted to surface points (:func:`jsmplx.keypoints.format_problem`;
        COCO hips), built once per format."""
        if fmt not in self._problems:
            known = fmt in keypoints.FORMATS
            self._problems[fmt] = keypoints.format_problem(self.problem, fmt) if known else (
                self.problem
            )  # fmt: skip
        return self._problems[fmt]

    def _fit_by_format(self, batch: Batch) -> tuple[dict, list[FitProblem]]:
        """:func:`jsmplx._fit.fit` of the real slots, one call per keypoint format (persons
        are fitted one per compiled call, so grouping does not change a result); the outputs
        merged back into slot order, and each slot's problem."""
        n = batch.n_valid
        cfg = self.options.config
        fmts = [str(getattr(r.raw, "keypoint_format", "") or "openpose25") for r in batch.rows]
        merged: dict = {}
        for fmt in dict.fromkeys(fmts):
            idx = np.asarray([i for i in range(n) if fmts[i] == fmt])
            out = fit(
                self.model,
                batch.keypoints[idx],
                batch.image_size[idx].astype(np.float64),
                prior=self.prior,
                focal_lengths=cfg.focal_length,
                schedule=self.schedule,
                options=self.fit_options,
                batch_size=batch.batch_size,
                problem=self.problem_for(fmt),
            )
            if len(idx) == n:
                merged = out
                break
            for k, v in out.items():
                if isinstance(v, np.ndarray):
                    merged.setdefault(k, np.zeros((n, *v.shape[1:]), v.dtype))[idx] = v
                else:
                    dst = merged.setdefault(k, [None] * n)
                    for j, i in enumerate(idx):
                        dst[i] = v[j]
        return merged, [self.problem_for(f) for f in fmts]


def make_engine(options: EngineOptions) -> SMPLifyXEngine:
    """:data:`jsmplx._pipeline.EngineFactory` of the SMPLify-X engine."""
    return SMPLifyXEngine(options)
