"""Bad bags (docs/reliability.md, "Bags"): v2x-bag info / repair and v2x-score name the bad file
in one line and exit 2 when nothing can be done; a bag whose metadata.yaml is missing or
unreadable, or whose MCAP is cut, is rebuilt by repair (from the MCAP), after which info says
complete and the score works; an unwritable score directory is one line, exit 2."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from support import bags as bag_helpers
from v2x_bringup.evaluation import score
from v2x_bringup.recording import bagtool

N = 30


@pytest.fixture(scope="module")
def good_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished bag of N exchanges (every contract topic) in small chunks."""
    from rclpy.serialization import serialize_message
    from v2x_bringup.recording import qos_to_rosbags
    from v2x_bringup.recording.bagtool import BagWriter

    from v2x_msgs_py import qos, topics

    bag = tmp_path_factory.mktemp("bags") / "good"
    w = BagWriter(bag, chunk_size_bytes=8192)
    w.open()
    conns = {t: w.add_topic(t, mt, [qos_to_rosbags(qos.profile_for(t))]) for t, mt in topics.TOPIC_TYPES.items()}
    w.write(conns[topics.SCENE], 1, serialize_message(bag_helpers.scene_message()))
    rng = np.random.default_rng(3)
    for k in range(N):
        for t, msg in bag_helpers.contract_messages(k, rng).items():
            w.write(conns[t], 10**9 + k * 10**8, serialize_message(msg))
    w.close()
    return bag


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _mcap(bag: Path) -> Path:
    return next(bag.glob("*.mcap"))


def _cut(bag: Path) -> None:
    data = _mcap(bag).read_bytes()
    _mcap(bag).write_bytes(data[: int(0.6 * len(data))])


#: (case, damage(bag), what repair does: "rebuilds" | "refuses", words naming the bad file)
DAMAGES: list[tuple[str, Callable[[Path], Any], str, tuple[str, ...]]] = [
    ("metadata-binary", lambda b: (b / "metadata.yaml").write_bytes(b"\xff\xfe garbage \x00"), "rebuilds",
     ("metadata.yaml", "cannot be read")),
    ("metadata-missing", lambda b: (b / "metadata.yaml").unlink(), "rebuilds", ("missing metadata.yaml",)),
    ("metadata-not-rosbag2", lambda b: (b / "metadata.yaml").write_text("foo: 1\n"), "rebuilds",
     ("metadata.yaml", "rosbag2_bagfile_information")),
    ("metadata-wrong-file", lambda b: (b / "metadata.yaml").write_text(
        (b / "metadata.yaml").read_text().replace("good.mcap", "other.mcap")), "rebuilds",
     ("metadata.yaml", "other.mcap")),
    ("mcap-cut", _cut, "rebuilds", ("good.mcap",)),
    ("mcap-empty", lambda b: _mcap(b).write_bytes(b""), "refuses", ("good.mcap", "empty")),
    ("mcap-garbage", lambda b: _mcap(b).write_bytes(b"garbage, not an mcap" * 50), "refuses",
     ("good.mcap", "magic")),
    ("two-mcaps", lambda b: shutil.copy(_mcap(b), b / "second.mcap"), "refuses", ("2 .mcap files",)),
]


def _run(main: Callable[[list[str]], int], argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    capsys.readouterr()
    try:
        code = main(argv)
    except SystemExit as exc:
        code = int(exc.code or 0)
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.parametrize(("case", "damage", "repair", "words"), DAMAGES, ids=[d[0] for d in DAMAGES])
def test_bad_bag_is_named_and_repaired_when_it_can_be(
    good_bag: Path, tmp_path: Path, case: str, damage: Callable[[Path], Any], repair: str, words: tuple[str, ...],
    capsys: pytest.CaptureFixture[str], one_line: Callable[..., str],
) -> None:
    bag = _copy(good_bag, tmp_path / "good")
    damage(bag)
    # v2x-score cannot use it: one line naming the file (a second .mcap file is not in the
    # metadata, so the score reads the bag as recorded)
    if case != "two-mcaps":
        code, _out, err = _run(score.main, [str(bag), "--out", str(tmp_path / "score")], capsys)
        assert code == 2, (case, err)
        one_line(err, "v2x-score: error:", *words)
    # v2x-bag info: a damaged but rebuildable bag is listed from its MCAP with a note naming the file
    code, out, err = _run(bagtool.main, ["info", str(bag)], capsys)
    if repair == "refuses":
        assert code == 2, (case, out, err)
        one_line(err, "v2x-bag: error:", *words)
    else:
        assert code == 0, (case, err)
        assert "complete:   False" in out and "v2x-bag repair" in out, out
    # v2x-bag repair
    code, out, err = _run(bagtool.main, ["repair", str(bag)], capsys)
    if repair == "refuses":
        assert code == 2, (case, out, err)
        one_line(err, "v2x-bag: error:", *words)
        return
    assert code == 0 and "repaired: kept" in out, (case, out, err)
    code, out, _ = _run(bagtool.main, ["info", str(bag)], capsys)
    assert code == 0 and "complete:   True" in out, out
    code, out, err = _run(score.main, [str(bag), "--out", str(tmp_path / "score")], capsys)
    assert code == 0, (case, err)
    kept = 1 + N * 9 if case != "mcap-cut" else None
    if kept is not None:
        assert f"messages:   {kept}" in _run(bagtool.main, ["info", str(bag)], capsys)[1]  # nothing lost


def test_unwritable_score_directory_is_one_line(good_bag: Path, capsys: pytest.CaptureFixture[str],
                                                one_line: Callable[..., str]) -> None:
    code, _out, err = _run(score.main, [str(good_bag), "--out", "/proc/nope", "--force"], capsys)
    assert code == 2
    one_line(err, "v2x-score: error:", "/proc/nope")


def test_not_a_bag_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                               one_line: Callable[..., str]) -> None:
    f = tmp_path / "notes.txt"
    f.write_text("hello")
    for main, argv in ((bagtool.main, ["info", str(f)]), (bagtool.main, ["repair", str(f)]), (score.main, [str(f)])):
        code, _out, err = _run(main, argv, capsys)
        assert code == 2
        one_line(err, str(f))
