"""jsmplx: batched SMPLify-X fitting of the SMPL-X body model to 2D keypoints, in JAX.

The public API is stated here once; modules whose names start with ``_`` are private.
Sub-modules with their own public API: :mod:`jsmplx.vposer`, :mod:`jsmplx.priors`,
:mod:`jsmplx.collision`, :mod:`jsmplx.openpose`, :mod:`jsmplx.synthetic`,
:mod:`jsmplx.evaluate`.
"""

from . import collision as collision
from . import openpose as openpose
from . import priors as priors
from . import vposer as vposer
from ._camera import estimate_depth as estimate_depth
from ._camera import project as project
from ._config import FitConfig as FitConfig
from ._config import load_config as load_config
from ._fit import HYPOTHESES as HYPOTHESES
from ._fit import FitOptions as FitOptions
from ._fit import FitResult as FitResult
from ._fit import Hypotheses as Hypotheses
from ._fit import SelfCollision as SelfCollision
from ._fit import fit as fit
from ._fit import fit_persons as fit_persons
from ._fit import fit_rows as fit_rows
from ._fit import make_hypotheses as make_hypotheses
from ._fit import prepare_frames as prepare_frames
from ._fit import self_collision as self_collision
from ._forward import SMPLXOutput as SMPLXOutput
from ._forward import SMPLXParams as SMPLXParams
from ._forward import forward as forward
from ._forward import full_pose as full_pose
from ._forward import zero_params as zero_params
from ._model import JOINT_NAMES as JOINT_NAMES
from ._model import VERTEX_JOINT_NAMES as VERTEX_JOINT_NAMES
from ._model import ModelFileError as ModelFileError
from ._model import SMPLXModel as SMPLXModel
from ._model import load_model as load_model
from ._objective import BodyPrior as BodyPrior
from ._objective import FitProblem as FitProblem
from ._objective import FitVariables as FitVariables
from ._objective import FrameData as FrameData
from ._objective import StageWeights as StageWeights
from ._objective import camera_objective as camera_objective
from ._objective import data_term as data_term
from ._objective import default_schedule as default_schedule
from ._objective import gmof as gmof
from ._objective import make_problem as make_problem
from ._objective import objective as objective
from ._objective import schedule_from_config as schedule_from_config
from ._objective import stage as stage
from ._safe_pickle import UnsafePickleError as UnsafePickleError
from ._solver import METHODS as METHODS
from ._solver import StrongWolfe as StrongWolfe
from ._solver import StrongWolfeLBFGS as StrongWolfeLBFGS
from ._solver import minimize as minimize
from ._subset import forward_joints as forward_joints
from ._subset import joints_model as joints_model

__version__ = "0.1.0"
