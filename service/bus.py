"""The service's Zenoh face: publishers of ``{prefix}/mission/state``, ``{prefix}/mission/path``
and ``{prefix}/control/telemetry``, the liveliness token ``{prefix}/alive/controller``, and a
queryable on ``{prefix}/mission/state`` (a get replies with the newest Mission document).

The session belongs to the app's lifespan; this class only declares on it and undeclares in
:meth:`close`. Puts never block (Zenoh's default congestion control drops), so the control
thread may publish. Without a session (tests) everything is a no-op.
"""

from __future__ import annotations

import json
import logging
import threading
from typing import Any

from hal.keys import Keys

__all__ = ["Bus"]

log = logging.getLogger(__name__)


def _dumps(doc: Any) -> str:
    return json.dumps(doc, separators=(",", ":"), allow_nan=False, default=float)


class Bus:
    def __init__(self, session: Any, keys: Keys) -> None:
        self.session = session
        self.keys = keys
        self.errors = 0
        self.published = {"state": 0, "path": 0, "telemetry": 0}
        self._latest_state: str | None = None
        self._lock = threading.Lock()
        self._decls: list = []
        self._pub_state = self._pub_path = self._pub_tel = None
        if session is None:
            return
        import zenoh

        self._pub_state = session.declare_publisher(keys.mission_state, express=True)
        self._pub_path = session.declare_publisher(keys.mission_path, express=True)
        self._pub_tel = session.declare_publisher(keys.telemetry, express=True)
        self._token = session.liveliness().declare_token(keys.alive_controller)
        self._queryable = session.declare_queryable(keys.mission_state, self._on_query)
        self._decls = [self._queryable, self._token, self._pub_tel, self._pub_path, self._pub_state]
        self._zenoh = zenoh

    def _put(self, pub, what: str, doc: Any) -> str | None:
        if pub is None:
            return None
        try:
            text = _dumps(doc)
            pub.put(text)
            self.published[what] += 1
            return text
        except Exception as exc:  # noqa: BLE001 - a bus problem must never stop the robot
            self.errors += 1
            if self.errors <= 5:
                log.warning("zenoh publish on %s failed: %s", what, exc)
            return None

    def state(self, doc: dict) -> None:
        text = self._put(self._pub_state, "state", doc)
        if text is not None:
            with self._lock:
                self._latest_state = text

    def path(self, doc: dict) -> None:
        self._put(self._pub_path, "path", doc)

    def telemetry(self, doc: dict) -> None:
        self._put(self._pub_tel, "telemetry", doc)

    def _on_query(self, query) -> None:
        with self._lock:
            text = self._latest_state
        try:
            if text is None:
                query.reply_err(_dumps({"error": "no mission yet"}))
            else:
                query.reply(self.keys.mission_state, text)
        except Exception as exc:  # noqa: BLE001
            log.debug("mission/state query reply failed: %s", exc)

    def close(self) -> None:
        for d in self._decls:
            try:
                d.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self._decls = []
        self._pub_state = self._pub_path = self._pub_tel = None
