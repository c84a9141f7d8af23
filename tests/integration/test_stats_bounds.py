"""The stats board is bounded, and malformed stats values change nothing (real Zenoh sessions)."""

from __future__ import annotations

import zenoh

from common.config import load_config
from common.runtime.supervisor import Supervisor
from common.stats import StatsBoard, number
from common.wire import bus, protocol
from tests.integration.conftest import wait_until


def test_ten_thousand_stats_ids_leave_the_board_within_its_bound(router, endpoint):
    board = StatsBoard(router, "sb", max_entries=256, max_bytes=1 << 20)
    keys = protocol.Keys("sb")
    with bus.open_session(mode="client", connect=[endpoint]) as s:
        bus.wait_for_subscriber(s, keys.stats("actor", "0"), 10)
        for i in range(10_000):
            body = protocol.encode_stats("actor", str(i), {"env_steps": i, "pad": "x" * 500})
            s.put(keys.stats("actor", str(i)), body, congestion_control=zenoh.CongestionControl.BLOCK)
        wait_until(lambda: board.get("actor", "9999"), 30, "the last stats message")
    entries, nbytes = board.size()
    assert entries <= 256 and nbytes <= 1 << 20
    assert board.evicted >= 10_000 - 256
    assert board.get("actor", "9999")["env_steps"] == 9999  # the newest stay
    board.close()


def test_a_string_or_none_in_any_stats_field_changes_nothing(tmp_path, endpoint):
    config = load_config(None, {"run": "bad", "run_dir": str(tmp_path), "listen": endpoint})
    sup = Supervisor(config, tmp_path / "c.toml", resume=False, layout=[])
    sup.open_bus()
    try:
        keys = protocol.Keys("bad")
        good = sup.totals()
        with bus.open_session(mode="client", connect=[endpoint]) as s:
            bus.wait_for_subscriber(s, keys.stats("replay", "0"), 10)
            fields = ("total_inserted", "updates", "updates_per_s", "steps_per_s", "mean_return", "success_rate")
            for bad in ("x", None, True, [1, 2]):
                for service in ("replay", "learner", "actor"):
                    s.put(keys.stats(service, "0"), protocol.encode_stats(service, "0", {f: bad for f in fields}))
            wait_until(lambda: sup.board.get("actor", "0").get("success_rate") == [1, 2], 10, "the last bad stats")
        totals = sup.totals()  # raised ValueError on "x" before
        assert totals == good
        assert number({"a": float("nan")}, "a", -1) == -1 and number({"a": 3}, "a") == 3
    finally:
        sup.session.close()


def test_stats_filed_under_another_services_key_are_rejected_not_believed(router, endpoint):
    """The key names the sender (the router's access rules check the key, not the payload): a payload that
    names another service, or another id, is counted and dropped."""
    board = StatsBoard(router, "sb")
    keys = protocol.Keys("sb")
    with bus.open_session(mode="client", connect=[endpoint]) as s:
        mine = keys.stats("actor", "0")
        bus.wait_for_subscriber(s, mine, 10)
        block = zenoh.CongestionControl.BLOCK
        s.put(mine, protocol.encode_stats("replay", "0", {"total_inserted": 10**15}), congestion_control=block)
        s.put(mine, protocol.encode_stats("actor", "1", {"env_steps": 10**15}), congestion_control=block)
        s.put(mine, protocol.encode_stats("actor", "0", {"env_steps": 5}), congestion_control=block)  # a fence
        wait_until(lambda: board.get("actor", "0"), 10, "the actor's own stats")
    assert board.get("replay", "0") == {} and board.get("actor", "1") == {}
    assert set(board.latest()) == {("actor", "0")} and board.get("actor", "0")["env_steps"] == 5
    assert board.rejected == 2
    board.close()
