"""Topic names of the contract (docs/conventions.md, "ROS 2 contract").

Relative, so that ``--ros-args -r`` remapping works.
"""

from __future__ import annotations

#: Relative names used inside nodes (remap these).
CSI = "csi"
PATHS = "paths"

#: Default absolute names of the graph.
RSU_CSI = "/v2x/rsu/csi"
CRU_CSI = "/v2x/cru/csi"
TRUTH = "/v2x/truth"
RSU_PATHS = "/v2x/rsu/paths"
CRU_PATHS = "/v2x/cru/paths"
FIX = "/v2x/fix"
TRACK = "/v2x/track"
SCENE = "/v2x/scene"
DIAGNOSTICS = "/diagnostics"
CLOCK = "/clock"

#: Every topic of the contract with its message type (recorder default list).
TOPIC_TYPES: dict[str, str] = {
    RSU_CSI: "sensor_msgs/msg/Image",
    CRU_CSI: "sensor_msgs/msg/Image",
    TRUTH: "nav_msgs/msg/Odometry",
    RSU_PATHS: "sensor_msgs/msg/PointCloud2",
    CRU_PATHS: "sensor_msgs/msg/PointCloud2",
    FIX: "geometry_msgs/msg/PoseWithCovarianceStamped",
    TRACK: "nav_msgs/msg/Odometry",
    SCENE: "visualization_msgs/msg/MarkerArray",
    DIAGNOSTICS: "diagnostic_msgs/msg/DiagnosticArray",
    CLOCK: "rosgraph_msgs/msg/Clock",
}

#: Exchange period of the RTT protocol [ns] (docs/conventions.md, "The job": every 100 ms).
EXCHANGE_PERIOD_NS = 100_000_000
