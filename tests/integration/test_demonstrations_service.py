"""The distributed actor picks up `agent.demo_episodes`: a real ActorServer (in this process, state mode) on a real
Zenoh router publishes the pilot's rows first, marked policy_version -1, and counts them in its stats."""

from __future__ import annotations

import threading

from common.agent.types import ACT_DIM, DEMO_VERSION
from common.config import load_config
from common.service import ServiceShell
from common.wire import protocol
from services.actor.server import ActorServer
from tests.integration.conftest import StatsWatch, wait_until, write_config


def test_the_actor_service_publishes_demonstrations_first(tmp_path, router, endpoint):
    cfg = load_config(write_config(tmp_path, endpoint, run="demo", env={"obs_mode": "state", "max_episode_steps": 50},
                                   agent={"demo_episodes": 1}, actor={"envs_per_actor": 2}))
    keys = protocol.Keys("demo")
    versions: list[int] = []
    sub = router.declare_subscriber(keys.transitions("0"), lambda s: versions.extend(protocol.decode_transition_message(
        s.payload.to_bytes(), cfg.obs_dim, ACT_DIM, state_dim=cfg.state_dim).batch.policy_version.tolist()))
    watch = StatsWatch(router, "demo")
    shell = ServiceShell("actor", "0", cfg, [endpoint], install_signals=False)
    server = ActorServer(shell, 0, cfg)
    thread = threading.Thread(target=server.serve, daemon=True)
    thread.start()
    try:
        wait_until(lambda: len(versions) >= 130, 30, "rows past the two 50-step demonstrations")
        assert versions[:100] == [DEMO_VERSION] * 100 and set(versions[100:]) == {0}  # then warm-up (no weights)
        watch.wait(lambda w: w.get("actor")["demo_steps"] == 100 and w.get("actor")["demo_episodes"] == 2, 10,
                   "the actor's stats to count the demonstrations")
    finally:
        shell.stop.set()
        thread.join(10)
        sub.undeclare()
        shell.close()
    assert not thread.is_alive()
