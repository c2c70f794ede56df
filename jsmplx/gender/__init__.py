"""The gender classifier of SMPLify-X (supplementary §9): crops, a ResNet-18, training, inference.

People are cropped by the §9.1 criteria (:func:`crop_box`), classified by a ResNet-18 with a
two-way head written in JAX (:func:`probabilities`), trained as in §9.2 (:func:`train`), and
labelled ``male`` / ``female`` when the classifier's confidence is at least 0.9, else
``neutral`` (:func:`label_folder` writes ``gender_pd`` into OpenPose JSON files). ImageNet
ResNet-18 weights load from a torchvision ``.pth`` without torch (:func:`load_imagenet`); a
small demonstration classifier trained on rendered procedural bodies ships with the package
(:func:`load_demo`).
"""

from ._crop import MIN_CROP_PX as MIN_CROP_PX
from ._crop import PART_GROUPS as PART_GROUPS
from ._crop import CropBox as CropBox
from ._crop import crop_box as crop_box
from ._crop import extract_crop as extract_crop
from ._infer import THRESHOLD as THRESHOLD
from ._infer import classify_crops as classify_crops
from ._infer import gender_label as gender_label
from ._infer import label_folder as label_folder
from ._io import demo_path as demo_path
from ._io import from_state_dict as from_state_dict
from ._io import load as load
from ._io import load_demo as load_demo
from ._io import load_imagenet as load_imagenet
from ._io import read_torchvision_state_dict as read_torchvision_state_dict
from ._io import replace_head as replace_head
from ._io import save as save
from ._io import to_state_dict as to_state_dict
from ._network import CLASSES as CLASSES
from ._network import INPUT_SIZE as INPUT_SIZE
from ._network import BasicBlock as BasicBlock
from ._network import Conv2d as Conv2d
from ._network import ResNetParams as ResNetParams
from ._network import features as features
from ._network import init as init
from ._network import logits as logits
from ._network import logits_train as logits_train
from ._network import preprocess as preprocess
from ._network import probabilities as probabilities
from ._synth import render_crops as render_crops
from ._synth import render_frames as render_frames
from ._train import TrainConfig as TrainConfig
from ._train import TrainResult as TrainResult
from ._train import classifier_loss as classifier_loss
from ._train import evaluate as evaluate
from ._train import heatmap_loss as heatmap_loss
from ._train import load_crop_folder as load_crop_folder
from ._train import mirror_keypoints as mirror_keypoints
from ._train import train as train

__all__ = [
    "MIN_CROP_PX", "PART_GROUPS", "CropBox", "crop_box", "extract_crop", "THRESHOLD",
    "classify_crops", "gender_label", "label_folder", "demo_path", "from_state_dict", "load",
    "load_demo", "load_imagenet", "read_torchvision_state_dict", "replace_head", "save",
    "to_state_dict", "CLASSES", "INPUT_SIZE", "BasicBlock", "Conv2d", "ResNetParams",
    "features", "init", "logits", "logits_train", "preprocess", "probabilities",
    "render_crops", "render_frames", "TrainConfig", "TrainResult", "classifier_loss",
    "evaluate", "heatmap_loss", "load_crop_folder", "mirror_keypoints", "train",
]  # fmt: skip
