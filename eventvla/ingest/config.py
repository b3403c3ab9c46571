"""The schema of ``eventvla import-logs``: the topic map (which topic feeds which LeRobot feature)
and the import options. The dataclasses hold every field and default; ``conf/import_logs.yaml`` and
the presets in ``conf/topic_map/`` hold only differences.

Usage:
    cfg = load_config("import_logs", ImportConfig, ["topic_map=sim", "inputs=[runs/x/logs]"])
"""

from __future__ import annotations

from dataclasses import dataclass, field

#: What to do with a grid frame where a stream has no sample young enough (see resample.py).
ON_MISSING = ("drop", "reject")
#: What to do with a gap (missing frames between kept ones, see resample.py): split the episode there,
#: reject the episode, or keep the frames (held samples) flagged 0 in the ``valid`` column.
ON_GAP = ("split", "reject", "keep")
START_METHODS = ("auto", "fork", "forkserver", "spawn")
STATE_AT = ("camera", "grid")


# CameraSpec and EventSpec are values of dict fields: OmegaConf builds such elements during the merge
# from their (frozen -> read-only) type, after load_config has made the schema writable, so these two
# cannot be frozen. They are still never mutated.
@dataclass
class CameraSpec:
    """One camera: ``sensor_msgs/Image`` (rgb8, bgr8, mono8) or ``sensor_msgs/CompressedImage``
    (jpeg, png) -> ``observation.images.<name>``.

    Attributes:
        topic: The image topic.
        max_age_s: A frame may hold the latest image up to this old (s); older means missing.
        image_size: ``[height, width]`` this camera is resized to (empty: the topic map's ``image_size``).
    """

    topic: str = ""
    max_age_s: float = 0.05
    image_size: list[int] = field(default_factory=list)


@dataclass(frozen=True)
class VectorSpec:
    """A float vector stream (state or action).

    Attributes:
        topic: ``sensor_msgs/JointState``, ``geometry_msgs/PoseStamped`` or ``std_msgs/Float64MultiArray``.
        field: JointState: ``position`` | ``velocity`` | ``effort``; PoseStamped: ``position``
            (x y z) | ``pose`` (x y z qx qy qz qw); Float64MultiArray: ``data``.
        names: JointState: the joints to take, in this order (empty: all, in message order).
            Float64MultiArray: one name per element (empty: ``d0 d1 ...``). Becomes the feature's names.
        max_age_s: A frame may hold the latest sample up to this old (s).
    """

    topic: str = ""
    names: list[str] = field(default_factory=list)
    max_age_s: float = 0.05
    field: str = "position"  # last: the attribute shadows dataclasses.field in the class body


@dataclass  # not frozen: see CameraSpec
class EventSpec:
    """A sparse event stream carried as ``event.<name>`` (int8, 1 on the frame of the event).

    Attributes:
        topic: ``std_msgs/String`` holding JSON (the sim world's ``/sim/perturbation``).
        kind_field: The JSON field naming the kind of event (kept in the sidecar).
    """

    topic: str = ""
    kind_field: str = "kind"


@dataclass(frozen=True)
class EpisodeSpec:
    """Where episodes start and where their task, instruction and condition come from.

    Precedence, lowest to highest: ``defaults``, ``filename_pattern``, the MCAP metadata record
    ``metadata_name``, the ``info_topic`` message, the command line (``task=``, ``instruction=``,
    ``condition=``).

    Attributes:
        marker_topic: Each message on this topic starts a new episode (by log time); messages
            before the first marker are ignored. Empty: one episode per log.
        info_topic: ``std_msgs/String`` JSON with ``task``, ``instruction``, ``condition``.
        metadata_name: Name of an MCAP metadata record holding the same keys.
        filename_pattern: Regex searched in the log's path; named groups ``task``, ``condition``,
            ``instruction`` fill those fields (e.g. ``(?P<task>\\w+)/(?P<condition>static|dynamic)/``).
        defaults: Values used when no source gives one.
    """

    marker_topic: str = ""
    info_topic: str = ""
    metadata_name: str = ""
    filename_pattern: str = ""
    defaults: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class TopicMap:
    """Which topic feeds which LeRobot feature (a preset of the ``topic_map`` config group).

    Attributes:
        name: The preset's name (recorded in the import summary).
        robot_type: LeRobot's ``robot_type``.
        fps: Rate of the frame grid every stream is resampled to (Hz).
        image_size: ``[height, width]`` every camera is resized to, unless its own ``image_size`` is set.
        grid_phase: The grid starts this fraction of a period after the latest first stamp, so that
            stamp jitter below half a period never makes a 30 Hz stream skip or repeat a sample.
        stamp_reorder_s: Header stamps of a stream may step back by up to this much (stamp jitter
            of a fast stream, e.g. 100 Hz joint states with a few ms of jitter): such samples are
            sorted by stamp. A larger step back is an error ("stamps go backwards").
        state_at: When the state is sampled for a frame: ``camera`` (default), at the stamp of the
            first camera's image used for that frame, so the state is the robot's at the moment the
            image shows; ``grid``, at the grid time like every other stream (half a period after
            the image with the default phase; the behaviour before this key existed).
        cameras: Camera name -> spec (feature ``observation.images.<name>``, stamps ``stamp.<name>``).
            The first one is the reference camera of ``state_at=camera``.
        state: ``observation.state`` (stamps ``stamp.state``).
        action: ``action`` (stamps ``stamp.action``).
        environment_state: Optional privileged state, ``observation.environment_state`` (stamps
            ``stamp.environment_state``; empty topic: none). The sim world's ``/sim/scene_state``
            (cube, plate and obstacle positions): supervision for training, never a policy input. Optional
            per log: a log without messages on it imports without the feature (one dataset needs
            it in every log or in none).
        events: Event name -> spec (feature ``event.<name>``).
        episode: Episode boundaries and metadata sources.
    """

    name: str = "custom"
    robot_type: str = "unknown"
    fps: int = 30
    image_size: list[int] = field(default_factory=lambda: [64, 64])
    grid_phase: float = 0.5
    stamp_reorder_s: float = 0.01
    state_at: str = "camera"
    cameras: dict[str, CameraSpec] = field(default_factory=dict)
    state: VectorSpec = field(default_factory=VectorSpec)
    action: VectorSpec = field(default_factory=VectorSpec)
    environment_state: VectorSpec = field(default_factory=VectorSpec)
    events: dict[str, EventSpec] = field(default_factory=dict)
    episode: EpisodeSpec = field(default_factory=EpisodeSpec)


def vector_streams(tm: TopicMap) -> dict[str, VectorSpec]:
    """The vector streams a topic map feeds, by stream name: ``state``, ``action`` and, when it has a
    topic, ``environment_state``."""
    out = {"state": tm.state, "action": tm.action}
    if tm.environment_state.topic:
        out["environment_state"] = tm.environment_state
    return out


@dataclass(frozen=True)
class ImportConfig:
    """Options of ``eventvla import-logs``.

    Attributes:
        inputs: Log files (``.mcap``, ``.bag``) or folders (rosbag2 folders, or folders searched
            recursively for logs).
        output_dir: The LeRobot dataset root to create.
        repo_id: LeRobot ``repo_id`` recorded in the dataset.
        topic_map: The topic map (choose a preset with ``topic_map=<name>``).
        task: Task name for every episode (overrides the log's). Where no source gives one, the
            episode's instruction as an identifier (``pick_up_the_cup``).
        instruction: Instruction for every episode (overrides the log's).
        condition: ``static`` or ``dynamic`` for every episode (overrides the log's).
        on_missing: ``drop`` the frames where a stream is older than its max age, or ``reject``
            the episode.
        on_gap: With ``on_missing=drop``, what a gap (dropped frames between kept ones) does:
            ``split`` the episode there into LeRobot episodes of their own (so that LeRobot's
            ``timestamp`` stays the time since the episode's first frame), ``reject`` the episode,
            or ``keep`` the gap's frames (each stream holds its last sample) with ``valid`` = 0.
        min_frames: An episode (or a piece of a split one) with fewer frames kept is rejected
            (pieces: dropped and counted).
        use_videos: Store cameras as videos (AV1); false stores PNG images in the Parquet files.
        workers: Processes that decode and write logs in parallel, each a contiguous share of the logs
            into a sub-dataset of its own, merged in input order (1: everything in this process). The
            dataset is the same for any number of workers.
        start_method: How worker processes start: ``auto`` (``fork`` on Linux, as PyTorch's DataLoader,
            else ``spawn``), ``fork``, ``forkserver`` or ``spawn`` (choose ``spawn`` when calling the
            importer from a process whose own threads are busy, where a fork may copy a held lock).
        skip_bad: Skip bad logs or episodes (listed in the summary, exit code 4) instead of failing.
        dry_run: Decode and validate everything, report, write nothing.
        overwrite: Replace an existing ``output_dir`` (with ranks: redo a finished rank; aggregate over a
            finished dataset).
        rank: This process's rank of a sharded import; -1 reads ``RANK`` / ``LOCAL_RANK`` (default 0).
        world_size: Ranks of a sharded import; -1 reads ``WORLD_SIZE`` / ``LOCAL_WORLD_SIZE`` (default 1).
            Above 1, rank r imports its contiguous share of the logs into
            ``<output_dir>/.ranks/rank-<r:05d>``; ``aggregate`` then merges them into ``output_dir``.
        aggregate: Merge the finished ranks of ``<output_dir>/.ranks`` into the dataset ``output_dir``
            (no inputs needed; the ranks' own config is recorded).
    """

    inputs: list[str] = field(default_factory=list)
    output_dir: str = "dataset"
    repo_id: str = "eventvla/dataset"
    topic_map: TopicMap = field(default_factory=TopicMap)
    task: str = ""
    instruction: str = ""
    condition: str = ""
    on_missing: str = "drop"
    on_gap: str = "split"
    min_frames: int = 2
    use_videos: bool = True
    workers: int = 2
    start_method: str = "auto"
    skip_bad: bool = False
    dry_run: bool = False
    overwrite: bool = False
    rank: int = -1
    world_size: int = -1
    aggregate: bool = False
