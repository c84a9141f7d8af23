"""What `mac chaos` saw of a run while it killed services, and its judgement: the run's invariants.

`ChaosMonitor` is fed the weights versions on the bus, every service's stats and each kill; its
`report()` checks that no transition was lost, weights versions only went up (on the bus and in every
actor process), no orphan process holds the run's lock and the run reached its ``max_steps`` (when it
has one) without failing, and counts the updates each learner restart lost.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field


@dataclass
class ChaosMonitor:
    """Pure bookkeeping of what was seen; `report()` judges it. Thread-safe."""

    bus_versions: list[int] = field(default_factory=list)
    backwards: list[str] = field(default_factory=list)
    learner_restarts: list[dict] = field(default_factory=list)
    kills: list[dict] = field(default_factory=list)
    _actor_versions: dict = field(default_factory=dict)  # (actor id, pid) -> last version
    _learner: tuple[int, int] | None = None  # (pid, last updates)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def on_weights(self, version: int) -> None:
        with self._lock:
            if self.bus_versions and version <= self.bus_versions[-1]:
                self.backwards.append(f"bus: version {version} after {self.bus_versions[-1]}")
            self.bus_versions.append(version)

    def on_stats(self, service: str, sid: str, fields: dict) -> None:
        pid = fields.get("pid")
        with self._lock:
            if service == "actor" and isinstance(fields.get("policy_version"), int):
                key, v = (sid, pid), fields["policy_version"]
                if v < self._actor_versions.get(key, -1):
                    self.backwards.append(f"actor {sid} (pid {pid}): version {v} after {self._actor_versions[key]}")
                self._actor_versions[key] = max(v, self._actor_versions.get(key, -1))
            elif service == "learner" and isinstance(fields.get("updates"), int):
                updates = fields["updates"]
                if self._learner is not None and self._learner[0] != pid:
                    self.learner_restarts.append({"old_updates": self._learner[1], "restored_updates": updates,
                                                  "updates_lost": max(0, self._learner[1] - updates)})
                self._learner = (pid, updates)

    def on_kill(self, name: str, pid: int) -> None:
        with self._lock:
            self.kills.append({"time": time.time(), "service": name, "pid": pid})

    def report(self, replay: dict, orphans: list[int], max_steps: int, env_steps: int, status: str) -> dict:
        with self._lock:
            reached = None if not max_steps else env_steps >= max_steps
            out = {
                "kills": len(self.kills),
                "killed": [k["service"] for k in self.kills],
                "lost": replay.get("lost"),
                "duplicates": replay.get("duplicates"),
                "missing": replay.get("missing"),
                "versions_monotonic": not self.backwards,
                "backwards": self.backwards[:20],
                "weights_broadcasts_seen": len(self.bus_versions),
                "learner_restarts": self.learner_restarts,
                "orphans": orphans,
                "env_steps": env_steps,
                "max_steps": max_steps,
                "reached_max_steps": reached,
                "run_status": status,
            }
        broke = []
        if out["lost"] != 0:
            broke.append(f"lost = {out['lost']}")
        if self.backwards:
            broke.append("weights versions went backwards")
        if orphans:
            broke.append(f"orphans {orphans}")
        if reached is False:
            broke.append(f"the run stopped at {env_steps} of {max_steps} env steps")
        if status == "failed":
            broke.append("the run failed")
        out["broken"] = broke
        out["ok"] = not broke
        return out

    @staticmethod
    def judge_hostile(report: dict, attacks: dict, before: dict, after: dict, replay: dict, learner: dict) -> dict:
        """`report` with the hostile actor's part: the run kept training after the first attack (learner updates
        and stored rows went up), no forged figure was believed, and what the services refused."""
        kept = bool(before) and after["updates"] > before["updates"] and after["inserted"] > before["inserted"]
        believed = int(replay.get("total_inserted") or 0) >= 10**15
        refused = {k: replay.get(k) for k in ("rejected", "rejected_bounds", "rejected_rate", "rejected_quota",
                                              "encode_errors", "actors_expired")}
        refused["weights_queries_refused"] = learner.get("weights_queries_refused")
        out = {**report, "hostile": {"attacks": {k: v for k, v in attacks.items() if v}, "kept_training": kept,
                                     "before": before, "after": after, "forged_stats_believed": believed,
                                     "refused": refused}}
        broke = list(report["broken"])
        if not kept:
            broke.append("the run did not keep training under attack")
        if believed:
            broke.append("a forged stats figure was believed")
        out["broken"], out["ok"] = broke, not broke
        return out
