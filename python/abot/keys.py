"""The names every part of abot shares: the columns of a UniACT dataset, the keys of a loader
batch and the meta files of a mix (docs/formats.md describes them)."""

# Columns of a member dataset (besides lerobot's timestamp, frame_index, episode_index, index
# and task_index).
ACTION = "action"
STATE = "observation.state"
ACTION_MASK = "action_mask"
SOURCE_EPISODE = "source_episode_index"
SUBTASK_INDEX = "subtask_index"
# The source's own state vector as recorded (privileged-state policies).
NATIVE_STATE = "observation.native_state"
IMAGE_PREFIX = "observation.images."

# Keys the loader adds to a batch.
CAMERA_MASK = "camera_mask"
INSTRUCTION = "instruction"
SUBTASK = "subtask"
EMBODIMENT_ID = "embodiment_id"
DATASET_ID = "dataset_id"

# Files of a mix, and the folder of its member datasets.
META_SOURCES = "meta/abot_sources.json"
META_STATS = "meta/abot_stats.json"
META_REPORT = "meta/abot_cleaning_report.json"
DATASETS = "datasets"
# What a recording by `abot sim record` adds to its LeRobot dataset.
META_SIM = "meta/abot_sim.json"
