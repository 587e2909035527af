"""Settings of recorder_node and player_node (docs/parameters.md; no ROS import)."""

from __future__ import annotations

from dataclasses import dataclass

from v2x_msgs_py.core.schema import setting

from v2x_msgs_py import topics

from .bagio import DEFAULT_CHUNK_SIZE_BYTES, MAX_CHUNK_SIZE_BYTES

#: Default period of the recorder's chunk flush [s]: a fifth of the 100 ms exchange period, so
#: that a SIGKILL loses at most the messages of one exchange at 10 Hz (docs/reliability.md,
#: bench/recorder.py); a chunk is also closed at the first message written after it is this old.
DEFAULT_FLUSH_PERIOD_S = 0.02


@dataclass(frozen=True)
class RecorderSettings:
    """recorder_node's parameters (recorder module docstring)."""

    bag_path: str = setting("", "bag directory to create; '' = bags/<run_name or UTC timestamp>/")
    run_name: str = setting("", "run name (default bag directory name, custom_data)")
    topics: tuple[str, ...] = setting(
        tuple(topics.TOPIC_TYPES), "topics to record: contract names, or 'name:pkg/msg/Type' for others"
    )
    chunk_size_bytes: int = setting(DEFAULT_CHUNK_SIZE_BYTES, "MCAP chunk size; a chunk is flushed when it closes",
                                    unit="bytes", lo=1024, hi=MAX_CHUNK_SIZE_BYTES)
    flush_period_s: float = setting(
        DEFAULT_FLUSH_PERIOD_S, "close and flush the pending chunk this often (steady clock; bounds what a "
        "SIGKILL loses)", unit="s", lo=0.005, hi=3600.0,
    )
    diagnostics_period_s: float = setting(1.0, "period of the /diagnostics report (steady clock)", unit="s",
                                          lo=0.01, hi=3600.0)
    queue_depth: int = setting(1000, "history depth of each subscription (reader side; >= the publishers')",
                               unit="messages", lo=1, hi=100_000)
    overwrite: bool = setting(False, "replace an existing bag at bag_path")


@dataclass(frozen=True)
class PlayerSettings:
    """player_node's parameters (player module docstring)."""

    bag_path: str = setting("", "bag directory to replay")
    rate_factor: float = setting(1.0, "playback speed (2.0 = twice as fast)", unit="1", lo=0.01, hi=100.0)
    start_offset_s: float = setting(0.0, "skip this much bag time from its start", unit="s", lo=0.0, hi=1.0e6)
    topics: tuple[str, ...] = setting(("",), "topics to replay ([] or [''] = all)")
    loop: bool = setting(False, "start again at the end")
    publish_clock: bool = setting(True, "publish /clock = recorded log time")
    clock_rate_hz: float = setting(100.0, "/clock publication rate", unit="Hz", lo=1.0, hi=10000.0)
    delay_s: float = setting(0.5, "wall time before playback starts, for discovery", unit="s", lo=0.0, hi=3600.0)
    tick_period_s: float = setting(0.002, "timer period of the playback loop", unit="s", lo=0.0001, hi=1.0)
    autostart: bool = setting(True, "play from a timer (false: drive publish_due/step yourself)")


__all__ = ["DEFAULT_FLUSH_PERIOD_S", "PlayerSettings", "RecorderSettings"]
