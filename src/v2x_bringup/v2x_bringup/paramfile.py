"""Reading the ROS parameter file of a scenario (config/intersection.yaml) outside ROS, so
that v2x-pipeline and v2x-study configure themselves from the same file the nodes load."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from v2x_channel_sim.core.scene import Scene, default_scene, load_scene


def section(params_file: Path | None, node: str) -> dict[str, Any]:
    """The ``ros__parameters`` of one node's section ({} without a file or section)."""
    if params_file is None:
        return {}
    data = yaml.safe_load(params_file.read_text()) or {}
    return dict((data.get(node) or {}).get("ros__parameters", {}))


def scene(params_file: Path | None) -> Scene:
    """The scene channel_sim_node would load (its ``scene_file``, "" = the built-in one)."""
    scene_file = str(section(params_file, "channel_sim").get("scene_file", "") or "")
    return load_scene(Path(scene_file)) if scene_file else default_scene()
