"""jsmplx: batched SMPLify-X fitting of the SMPL-X body model to 2D keypoints, in JAX.

The public API is stated here once; modules whose names start with ``_`` are private.
"""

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
from ._safe_pickle import UnsafePickleError as UnsafePickleError

__version__ = "0.1.0"
