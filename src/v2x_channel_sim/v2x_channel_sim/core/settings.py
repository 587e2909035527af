"""Settings of channel_sim_node (docs/parameters.md): the scene, the run (seed, clock model of
the CRU) and the pacing of publication. The radio and array come from the scene file."""

from __future__ import annotations

from dataclasses import dataclass

from v2x_msgs_py.core.schema import setting

from .raytrace import MAX_ORDER_LIMIT
from .simulate import (
    DEFAULT_CLOCK_BIAS_STD_S,
    DEFAULT_CLOCK_BIAS_WALK_STD_S,
    DEFAULT_CLOCK_DRIFT_PPM,
    DEFAULT_REPLY_TIME_S,
)

_INT64_MAX = 2**63 - 1


@dataclass(frozen=True)
class ChannelSimSettings:
    """channel_sim_node's parameters (node module docstring)."""

    scene_file: str = setting("", "scene YAML file; empty = the built-in intersection", group="scene")
    seed: int = setting(0, "run seed (noise and clock bias)", unit="1", lo=0, hi=2**31 - 1, group="run")
    max_order: int = setting(2, "maximum reflection order", unit="1", lo=0, hi=MAX_ORDER_LIMIT, group="scene")
    start_stamp_ns: int = setting(0, "stamp of exchange 0; 0 = 1_000_000_000 (t = 1 s)", unit="ns", lo=0,
                                  hi=_INT64_MAX // 2, group="run")
    clock_bias_std_s: float = setting(DEFAULT_CLOCK_BIAS_STD_S, "std of the initial CRU clock bias", unit="s",
                                      lo=0.0, hi=1e-3, group="run")
    clock_bias_walk_std_s: float = setting(DEFAULT_CLOCK_BIAS_WALK_STD_S, "std of the clock-bias step per exchange",
                                           unit="s", lo=0.0, hi=1e-3, group="run")
    reply_time_s: float = setting(DEFAULT_REPLY_TIME_S, "CRU reply time between DL reception and UL", unit="s",
                                  lo=0.0, hi=1.0, group="run")
    clock_drift_ppm: float = setting(DEFAULT_CLOCK_DRIFT_PPM, "CRU clock drift over the reply time", unit="ppm",
                                     lo=-1e3, hi=1e3, group="run")
    rate_hz: float = setting(10.0, "exchange publication rate (wall clock)", unit="Hz", lo=0.0, lo_open=True,
                             hi=1000.0, group="pacing")
    use_sim_clock: bool = setting(False, "publish /clock (the exchange stamps) and run on simulated time",
                                  group="pacing")
    rate_factor: float = setting(1.0, "simulated time runs this many times faster than real time", unit="1",
                                 lo=0.0, lo_open=True, hi=10000.0, group="pacing")
    loop: bool = setting(False, "start a new lap (seed + lap) at the end of the trajectory", group="pacing")
    start_delay_s: float = setting(1.0, "wall time to wait before the first exchange", unit="s", lo=0.0, hi=3600.0,
                                   group="pacing")
    wait_for_subscribers: int = setting(
        0, "before the first exchange, also wait until each CSI publisher has this many matched subscriptions and "
        "the truth publisher at least one (0 = do not wait)", unit="1", lo=0, hi=1000, group="pacing",
    )
    max_exchanges: int = setting(0, "stop after this many exchanges; 0 = no limit", unit="1", lo=0, hi=2**31 - 1,
                                 group="pacing")


#: Every schema whose settings are channel_sim_node parameters (one parameter-file section).
NODE_SCHEMAS: tuple[type, ...] = (ChannelSimSettings,)

__all__ = ["NODE_SCHEMAS", "ChannelSimSettings"]
