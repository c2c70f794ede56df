"""jsmplx: batched SMPLify-X fitting of the SMPL-X body model to 2D keypoints, in JAX.

The public API is stated here once; modules whose names start with ``_`` are private.
Sub-modules with their own public API: :mod:`jsmplx.vposer`, :mod:`jsmplx.priors`,
:mod:`jsmplx.collision`, :mod:`jsmplx.openpose`, :mod:`jsmplx.keypoints`,
:mod:`jsmplx.synthetic`, :mod:`jsmplx.evaluate`, :mod:`jsmplx.sequence`, :mod:`jsmplx.gender`.
``__all__`` lists every public name.
"""

from . import collision as collision
from . import evaluate as evaluate
from . import gender as gender
from . import keypoints as keypoints
from . import openpose as openpose
from . import priors as priors
from . import vposer as vposer
from ._backend import backend_choices as backend_choices
from ._backend import cpu_device_count as cpu_device_count
from ._camera import estimate_depth as estimate_depth
from ._camera import project as project
from ._cli import main as main
from ._config import FitConfig as FitConfig
from ._config import load_config as load_config
from ._data import Batch as Batch
from ._data import PersonRow as PersonRow
from ._engine import SMPLifyXEngine as SMPLifyXEngine
from ._engine import make_engine as make_engine
from ._evalset import EvalSet as EvalSet
from ._evalset import NoiseOptions as NoiseOptions
from ._evalset import corrupt_targets as corrupt_targets
from ._evalset import make_eval_set as make_eval_set
from ._fit import HYPOTHESES as HYPOTHESES
from ._fit import FitOptions as FitOptions
from ._fit import FitResult as FitResult
from ._fit import Hypotheses as Hypotheses
from ._fit import SelfCollision as SelfCollision
from ._fit import curvature_scale as curvature_scale
from ._fit import fit as fit
from ._fit import fit_persons as fit_persons
from ._fit import fit_rows as fit_rows
from ._fit import initial_orientations as initial_orientations
from ._fit import make_hypotheses as make_hypotheses
from ._fit import prepare_frames as prepare_frames
from ._fit import self_collision as self_collision
from ._forward import SMPLXOutput as SMPLXOutput
from ._forward import SMPLXParams as SMPLXParams
from ._forward import forward as forward
from ._forward import full_pose as full_pose
from ._forward import zero_params as zero_params
from ._model import JOINT_NAMES as JOINT_NAMES
from ._model import SMPLX_PARENTS as SMPLX_PARENTS
from ._model import VERTEX_JOINT_NAMES as VERTEX_JOINT_NAMES
from ._model import ModelFileError as ModelFileError
from ._model import SMPLXModel as SMPLXModel
from ._model import load_model as load_model
from ._objective import BodyPrior as BodyPrior
from ._objective import FitProblem as FitProblem
from ._objective import FitVariables as FitVariables
from ._objective import FrameData as FrameData
from ._objective import StageWeights as StageWeights
from ._objective import body_params as body_params
from ._objective import camera_objective as camera_objective
from ._objective import data_term as data_term
from ._objective import default_schedule as default_schedule
from ._objective import gmof as gmof
from ._objective import make_problem as make_problem
from ._objective import objective as objective
from ._objective import schedule_from_config as schedule_from_config
from ._objective import stage as stage
from ._openpose_io import KeypointError as KeypointError
from ._openpose_io import read_keypoints as read_keypoints
from ._pipeline import DemoDataWriter as DemoDataWriter
from ._pipeline import EngineFactory as EngineFactory
from ._pipeline import EngineOptions as EngineOptions
from ._pipeline import FitEngine as FitEngine
from ._pipeline import PersonResult as PersonResult
from ._pipeline import RunOptions as RunOptions
from ._pipeline import RunSummary as RunSummary
from ._pipeline import run_fit as run_fit
from ._pipeline import run_render as run_render
from ._pipeline import write_scene as write_scene
from ._posegen import sample_body_poses as sample_body_poses
from ._render import Raster as Raster
from ._render import RasterCrop as RasterCrop
from ._render import crop_raster as crop_raster
from ._render import rasterize as rasterize
from ._render import render_overlay as render_overlay
from ._render import render_scene as render_scene
from ._render import render_side_view as render_side_view
from ._safe_pickle import UnsafePickleError as UnsafePickleError
from ._solver import METHODS as METHODS
from ._solver import LBFGSMemory as LBFGSMemory
from ._solver import SolveStats as SolveStats
from ._solver import StrongWolfe as StrongWolfe
from ._solver import StrongWolfeLBFGS as StrongWolfeLBFGS
from ._solver import minimize as minimize
from ._solver import minimize_stages as minimize_stages
from ._subset import forward_joints as forward_joints
from ._subset import joints_model as joints_model
from ._sweep import DEFAULT_FACTORS as DEFAULT_FACTORS
from ._sweep import SweepResult as SweepResult
from ._sweep import perturbed_schedules as perturbed_schedules
from ._sweep import plot_sensitivity as plot_sensitivity
from ._sweep import run_sweep as run_sweep

__version__ = "0.1.0"


def __getattr__(name: str) -> object:
    """:mod:`jsmplx.synthetic` (trimesh, scipy) and :mod:`jsmplx.sequence` (scipy) are imported
    on first use: ``jsmplx fit`` on images does not need them at start-up."""
    if name in ("synthetic", "sequence"):
        import importlib

        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

__all__ = [
    "collision",
    "evaluate",
    "gender",
    "keypoints",
    "openpose",
    "priors",
    "sequence",
    "synthetic",
    "vposer",
    "backend_choices",
    "cpu_device_count",
    "estimate_depth",
    "project",
    "main",
    "FitConfig",
    "load_config",
    "Batch",
    "PersonRow",
    "SMPLifyXEngine",
    "make_engine",
    "EvalSet",
    "NoiseOptions",
    "corrupt_targets",
    "make_eval_set",
    "HYPOTHESES",
    "Hypotheses",
    "fit_persons",
    "make_hypotheses",
    "FitOptions",
    "FitResult",
    "SelfCollision",
    "curvature_scale",
    "fit",
    "fit_rows",
    "initial_orientations",
    "prepare_frames",
    "self_collision",
    "SMPLXOutput",
    "SMPLXParams",
    "forward",
    "full_pose",
    "zero_params",
    "JOINT_NAMES",
    "SMPLX_PARENTS",
    "VERTEX_JOINT_NAMES",
    "ModelFileError",
    "SMPLXModel",
    "load_model",
    "BodyPrior",
    "FitProblem",
    "FitVariables",
    "FrameData",
    "StageWeights",
    "body_params",
    "camera_objective",
    "data_term",
    "default_schedule",
    "gmof",
    "make_problem",
    "objective",
    "schedule_from_config",
    "stage",
    "KeypointError",
    "read_keypoints",
    "DemoDataWriter",
    "EngineFactory",
    "EngineOptions",
    "FitEngine",
    "Raster",
    "RasterCrop",
    "PersonResult",
    "RunOptions",
    "RunSummary",
    "run_fit",
    "run_render",
    "write_scene",
    "sample_body_poses",
    "rasterize",
    "crop_raster",
    "render_overlay",
    "render_scene",
    "render_side_view",
    "UnsafePickleError",
    "METHODS",
    "StrongWolfe",
    "StrongWolfeLBFGS",
    "LBFGSMemory",
    "SolveStats",
    "minimize",
    "minimize_stages",
    "forward_joints",
    "joints_model",
    "DEFAULT_FACTORS",
    "SweepResult",
    "perturbed_schedules",
    "plot_sensitivity",
    "run_sweep",
]
