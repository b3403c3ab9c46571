"""Teleop logs (ROS 2 MCAP, ROS 1 bags, rosbag2 folders) -> LeRobot v3 datasets.

Usage:
    from eventvla.ingest import ImportConfig, import_logs
    report = import_logs(ImportConfig(inputs=["runs/x/logs"], output_dir="runs/x/dataset"))
"""

from eventvla.ingest.config import CameraSpec, EpisodeSpec, EventSpec, ImportConfig, TopicMap, VectorSpec
from eventvla.ingest.importer import ImportReport, import_logs

__all__ = ["CameraSpec", "EpisodeSpec", "EventSpec", "ImportConfig", "ImportReport", "TopicMap", "VectorSpec",
           "import_logs"]
