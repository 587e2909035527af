"""What the one-process graph puts in its executor's wait set (docs/pipeline.md, Performance).

rclpy rebuilds the wait set from every entity before each wait, so each entity costs time per
wait; the graph keeps what a user relies on: parameter services on every node, QoS event
handlers on the subscriptions of the chain (rclpy warns there about an incompatible
publisher), the recorder's graph check instead of twenty handlers of its own.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from v2x_bringup.pipeline.pipeline import SERVING_ORDER, RunOptions, run_in_process

ROOT = Path(__file__).resolve().parents[2]
PARAMS = ROOT / "config" / "intersection.yaml"


def test_graph_entities_and_serving_order(tmp_path: Path) -> None:
    from rclpy.event_handler import EventHandler
    from v2x_bringup.pipeline.executor import OrderedExecutor

    opts = RunOptions(PARAMS, tmp_path / "bag", rate_factor=1.0, seed=1, max_exchanges=1)
    opts.extra["channel_sim"] = {"start_delay_s": 3600.0}  # the graph is built, no exchange runs
    seen: dict[str, Any] = {}

    def inspect(nodes: dict[str, Any]) -> None:
        executor = nodes["recorder"].executor
        seen["executor"] = executor
        seen["order"] = [n.get_name() for n in executor.get_nodes()]
        for name, node in nodes.items():
            subs = list(node.subscriptions)
            own_pubs = [p for p in node.publishers if p.topic_name != "/parameter_events"]
            seen[name] = {
                "services": sorted(s.srv_name.rsplit("/", 1)[1] for s in node.services),
                "pub_handlers": sum(len(p.event_handlers) for p in own_pubs),
                "sub_handlers": [len(s.event_handlers) for s in subs],
                "waitables": sum(isinstance(w, EventHandler) for w in node.waitables),
                "n_pubs": len(own_pubs),
            }
        raise KeyboardInterrupt  # run_in_process finishes the bag and tears the graph down

    run_in_process(opts, on_nodes=inspect)
    assert isinstance(seen["executor"], OrderedExecutor)
    assert seen["order"] == list(SERVING_ORDER)
    params = ["describe_parameters", "get_parameter_types", "get_parameters", "list_parameters", "set_parameters",
              "set_parameters_atomically"]  # fmt: skip
    for name in SERVING_ORDER:
        info = seen[name]
        assert set(params) <= set(info["services"]), (name, info["services"])
        assert info["n_pubs"] >= 1 and info["pub_handlers"] == 0, (name, info)
    # incompatible QoS and incompatible type, on every subscription of the chain; the chain runs
    # on the simulator's clock (use_sim_time: rclpy's /clock subscription, with its handlers);
    # (estimator_dl subscribes the UL paths too: joint_dl, on in the parameter file)
    assert seen["estimator_ul"]["sub_handlers"] == [2, 2] and seen["estimator_dl"]["sub_handlers"] == [2, 2, 2]
    assert seen["tracker"]["sub_handlers"] == [2, 2, 2]
    assert seen["recorder"]["sub_handlers"] == [0] * 10
    # what is left of the event handlers: the chain's and rclpy's /parameter_events publishers'
    # (+ 2: the DL estimator's ul_paths subscription, joint_dl)
    assert sum(seen[n]["waitables"] for n in SERVING_ORDER) == 2 + 2 + 4 + 5 * 2 + 3 * 2 + 2


def test_pairing_buffer_spans_the_same_wall_time_at_any_rate(tmp_path: Path) -> None:
    """At F x real time the tracker's pairing buffer holds F times the parameter file's 16
    exchanges (1.6 s of wall time either way), capped at the parameter's range."""
    from v2x_tracker.core.settings import TrackerNodeSettings

    assert TrackerNodeSettings().buffer_size == 16
    def tracker_overrides(f: float) -> dict[str, object]:
        given = RunOptions(PARAMS, tmp_path / "b", f).overrides()["tracker"]
        return {k: v for k, v in given.items() if k != "use_sim_time"}

    sizes = {f: tracker_overrides(f) for f in (1.0, 2.5, 50.0, 5000.0)}
    assert sizes[1.0] == {}  # real time: the file's value stands
    assert sizes[2.5] == {"buffer_size": 40} and sizes[50.0] == {"buffer_size": 800}
    assert sizes[5000.0] == {"buffer_size": 10_000}
    explicit = RunOptions(PARAMS, tmp_path / "b", 50.0, extra={"tracker": {"buffer_size": 5}})
    assert explicit.overrides()["tracker"]["buffer_size"] == 5  # the caller's choice wins
    # estimator_dl's observations waiting for their UL paths: the same scaling
    assert RunOptions(PARAMS, tmp_path / "b", 2.5).overrides()["estimator_dl"]["ul_paths_buffer"] == 40
    assert "ul_paths_buffer" not in RunOptions(PARAMS, tmp_path / "b", 1.0).overrides()["estimator_dl"]
