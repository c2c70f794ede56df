"""VPoser, the variational body-pose prior of SMPLify-X, as pure JAX functions.

Load the published weights without torch (:func:`load`), encode and decode poses
(:func:`encode`, :func:`decode`), initialise and train a prior on AMASS-style data
(:func:`init`, :func:`train`). A small demonstration prior trained on synthetic poses ships with
the package (:func:`load_demo`).
"""

from ._checkpoint import UnsafeCheckpointError as UnsafeCheckpointError
from ._checkpoint import read_torch_checkpoint as read_torch_checkpoint
from ._io import demo_path as demo_path
from ._io import from_state_dict as from_state_dict
from ._io import load as load
from ._io import load_demo as load_demo
from ._io import save as save
from ._network import BatchNorm as BatchNorm
from ._network import DecoderWeights as DecoderWeights
from ._network import Linear as Linear
from ._network import VPoserParams as VPoserParams
from ._network import decode as decode
from ._network import decoder_weights as decoder_weights
from ._network import encode as encode
from ._network import init as init
from ._network import pose_to_matrot as pose_to_matrot
from ._train import TrainConfig as TrainConfig
from ._train import TrainResult as TrainResult
from ._train import load_amass_poses as load_amass_poses
from ._train import train as train
from ._train import vposer_losses as vposer_losses

__all__ = [
    "UnsafeCheckpointError",
    "read_torch_checkpoint",
    "VPoserParams",
    "Linear",
    "BatchNorm",
    "encode",
    "decode",
    "DecoderWeights",
    "decoder_weights",
    "init",
    "pose_to_matrot",
    "load",
    "save",
    "from_state_dict",
    "demo_path",
    "load_demo",
    "TrainConfig",
    "TrainResult",
    "train",
    "vposer_losses",
    "load_amass_poses",
]
