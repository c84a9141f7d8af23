"""--max-steps is kept by the actors: a real ActorServer (in this process, state mode) on a real Zenoh router, with
this test playing the replay's flow messages, takes no step before it knows what the run holds and stops within a
step of the run's budget (the rows the replay has taken in, other actors' included)."""

from __future__ import annotations

import threading
import time

from common.agent.types import ACT_DIM
from common.config import load_config
from common.service import ServiceShell
from common.wire import protocol
from services.actor.server import ActorServer
from tests.integration.conftest import wait_until, write_config

EPOCH = 0x5EED


def test_an_actor_takes_no_step_before_the_first_flow_and_stops_at_the_runs_budget(tmp_path, router, endpoint):
    cfg = load_config(write_config(tmp_path, endpoint, run="budget", env={"obs_mode": "state"},
                                   actor={"envs_per_actor": 2, "publish_batch": 16, "publish_interval_s": 0.05},
                                   **{"": {"max_steps": 300}}))
    keys = protocol.Keys("budget")
    lock = threading.Lock()
    got = {"rows": 0, "incarnation": 0}

    def on_rows(sample) -> None:
        m = protocol.decode_transition_message(sample.payload.to_bytes(), cfg.obs_dim, ACT_DIM,
                                               state_dim=cfg.state_dim)
        with lock:
            got["incarnation"] = m.stream.incarnation
            got["rows"] = max(got["rows"], m.stream.first_seq + len(m.batch))

    sub = router.declare_subscriber(keys.transitions("0"), on_rows)
    flow = router.declare_publisher(keys.flow)
    shell = ServiceShell("actor", "0", cfg, [endpoint], install_signals=False)
    server = ActorServer(shell, 0, cfg)
    thread = threading.Thread(target=server.serve, daemon=True)
    thread.start()
    try:
        time.sleep(1.5)
        assert got["rows"] == 0, "the actor stepped before it heard what the run holds"
        earlier = 100  # rows the run took in before this actor (a resume, another actor)
        done = threading.Event()

        def replay() -> None:  # what the replay sends every quarter second, here faster
            while not done.wait(0.05):
                with lock:
                    rows, inc = got["rows"], got["incarnation"]
                marks = {server.writer.actor_id: protocol.ActorMark(inc, rows, rows)} if inc else {}
                flow.put(protocol.encode_flow(True, earlier + rows, EPOCH, marks, inserted=earlier + rows))

        feeder = threading.Thread(target=replay, daemon=True)
        feeder.start()
        try:
            wait_until(lambda: got["rows"] >= 200, 30, "the actor to fill the run's budget")
            time.sleep(1.5)  # it goes on hearing flow messages: no more rows
            assert 200 <= got["rows"] <= 200 + cfg.actor.envs_per_actor, got["rows"]
            assert server.writer.n == 0  # nothing held back unsent
            assert server.stats()["budget_wait_s"] > 1.0
        finally:
            done.set()
            feeder.join(5)
    finally:
        shell.stop.set()
        thread.join(10)
        sub.undeclare()
        flow.undeclare()
        shell.close()
    assert not thread.is_alive()
