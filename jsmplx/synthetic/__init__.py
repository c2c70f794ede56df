"""The embedded default body: a procedural SMPL-X-layout model and synthetic ground truth.

A stand-in for the licensed SMPL-X files — same file format, same code path through
``jsmplx.load_model`` and ``jsmplx.forward`` — generated deterministically from named
anthropometric parameters. It is *not* a statistical body model: see README.md in this folder.
"""

from ._build import GENDER_VERSION as GENDER_VERSION
from ._build import GENERATOR_VERSION as GENERATOR_VERSION
from ._build import cache_dir as cache_dir
from ._build import gendered_arrays as gendered_arrays
from ._build import generate_arrays as generate_arrays
from ._build import layout_arrays as layout_arrays
from ._build import model_path as model_path
from ._build import trait_betas as trait_betas
from ._build import write_models as write_models
from ._frames import Frame as Frame
from ._frames import make_frames as make_frames
from ._frames import write_frames as write_frames
from ._shape import EXPRESSION_NAMES as EXPRESSION_NAMES
from ._spec import GENDER_SPECS as GENDER_SPECS
from ._spec import SHAPE_TRAITS as SHAPE_TRAITS
from ._spec import BodySpec as BodySpec
