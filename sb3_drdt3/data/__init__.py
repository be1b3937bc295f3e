"""Offline trajectory data: loading datasets into a TrajectoryBuffer, sampling K-step windows, building datasets."""

from sb3_drdt3.data._minari import dataset_exists, minari_root
from sb3_drdt3.data.buffer import TrajectoryBatch, TrajectoryBuffer
from sb3_drdt3.data.checks import ACTION_BOUND_TOLERANCE, check_action_space
from sb3_drdt3.data.collect import collect_dataset, concatenate_datasets, replay_buffer_to_minari
from sb3_drdt3.data.d4rl import D4RL_REF_SCORES, d4rl_normalized_score
from sb3_drdt3.data.errors import DatasetError
from sb3_drdt3.data.loaders import load_trajectories
from sb3_drdt3.data.spaces import DICT_KEY_ORDER, flatten_observation, flatten_space

__all__ = [
    "ACTION_BOUND_TOLERANCE",
    "D4RL_REF_SCORES",
    "DICT_KEY_ORDER",
    "DatasetError",
    "check_action_space",
    "d4rl_normalized_score",
    "dataset_exists",
    "minari_root",
    "TrajectoryBatch",
    "TrajectoryBuffer",
    "collect_dataset",
    "concatenate_datasets",
    "flatten_observation",
    "flatten_space",
    "load_trajectories",
    "replay_buffer_to_minari",
]
