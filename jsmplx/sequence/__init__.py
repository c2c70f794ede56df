"""Video: tracked persons, temporal coherence, one shape per person, animation files out.

Persons are tracked across the frames of a video (:func:`track_persons`), every track is fitted
with the SMPLify-X terms plus temporal terms over overlapping windows with one shape per track
(:func:`fit_tracks`, :func:`solve_windows`), and each track is written as an animation file in
the AMASS SMPL-X layout (:func:`amass_arrays`, :func:`write_amass`). :func:`make_sequence`
generates synthetic videos of the embedded body with ground truth.
"""

from ._amass import POSE_SLICES as POSE_SLICES
from ._amass import amass_arrays as amass_arrays
from ._amass import read_amass as read_amass
from ._amass import write_amass as write_amass
from ._demo import evaluate_run as evaluate_run
from ._driver import fit_tracks as fit_tracks
from ._driver import interpolate_missing as interpolate_missing
from ._metrics import acceleration_error as acceleration_error
from ._metrics import sequence_metrics as sequence_metrics
from ._motion import SyntheticSequence as SyntheticSequence
from ._motion import make_sequence as make_sequence
from ._motion import motion_angles as motion_angles
from ._motion import write_sequence as write_sequence
from ._run import SequenceRun as SequenceRun
from ._run import read_video_keypoints as read_video_keypoints
from ._run import run_sequence as run_sequence
from ._solve import SequenceOptions as SequenceOptions
from ._solve import SequenceVariables as SequenceVariables
from ._solve import blend_windows as blend_windows
from ._solve import frame_variables as frame_variables
from ._solve import sequence_objective as sequence_objective
from ._solve import solve_windows as solve_windows
from ._solve import window_starts as window_starts
from ._temporal import TemporalWeights as TemporalWeights
from ._temporal import default_temporal_weights as default_temporal_weights
from ._temporal import difference as difference
from ._temporal import temporal_terms as temporal_terms
from ._tracking import Track as Track
from ._tracking import identity_switches as identity_switches
from ._tracking import keypoint_box as keypoint_box
from ._tracking import match_cost as match_cost
from ._tracking import track_persons as track_persons
