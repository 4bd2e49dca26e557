"""Build the Zenoh configuration every process of the project uses, from flags and a file.

Layering, lowest to highest priority:

1. the project's defaults: ``mode`` peer, multicast scouting **off**, no listen endpoint (a
   peer does not open a wildcard ``tcp/[::]:0`` listener on every interface) and a short
   connect retry period (a peer finds a restarted ``sim_robot`` within about a second);
2. an optional Zenoh JSON5 (or YAML) config file (``--zenoh-config FILE``): whatever it sets
   replaces the project's defaults;
3. the flags: ``--listen`` / ``--connect`` endpoints (when given) replace the file's.

Gossip scouting stays on (Zenoh's default) so that peers connected to one another learn each
other's listen locators; it only travels over links that exist and only advertises the
endpoints the processes listen on, so when every endpoint is loopback the mesh stays on
loopback. Multicast scouting, the one mechanism that reaches the LAN on its own, is off unless
asked for (``multicast=True`` or a config file that enables it).
"""

from __future__ import annotations

import argparse
import json
import os
import re
from collections.abc import Iterable, Sequence

import zenoh

__all__ = ["DEFAULT_PREFIX", "add_zenoh_args", "config_from_args", "make_config"]

DEFAULT_PREFIX = "khepera"

#: connect retry (ms): Zenoh's own default starts at 1 s and backs off to 4 s.
_CONNECT_RETRY = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}


def _clean_error(exc: BaseException) -> str:
    """Zenoh's error text without the Rust source locations it appends."""
    text = str(exc)
    text = re.sub(r" at /\S+?\.rs:\d+\.?", "", text)
    return text.strip()


def _load_file(path: str) -> zenoh.Config:
    if not os.path.isfile(path):
        raise ValueError(f"zenoh config file not found: {path}")
    try:
        if path.lower().endswith((".yaml", ".yml")):
            return zenoh.Config.from_file(path)
        with open(path, encoding="utf-8") as fh:
            return zenoh.Config.from_json5(fh.read())
    except zenoh.ZError as exc:
        raise ValueError(f"invalid zenoh config file {path}: {_clean_error(exc)}") from None
    except OSError as exc:
        raise ValueError(f"cannot read zenoh config file {path}: {exc.strerror}") from None


def _is_unset(conf: zenoh.Config, key: str, default_json: str | None = None) -> bool:
    """True when ``key`` was not set (``null``, or equal to Zenoh's built-in default)."""
    value = json.loads(conf.get_json(key))
    if value is None:
        return True
    return default_json is not None and value == json.loads(default_json)


def _insert(conf: zenoh.Config, key: str, value) -> None:
    try:
        conf.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        raise ValueError(f"invalid zenoh setting {key}={value!r}: {_clean_error(exc)}") from None


def make_config(
    listen: Iterable[str] = (),
    connect: Iterable[str] = (),
    config_file: str | None = None,
    multicast: bool | None = None,
    mode: str | None = None,
) -> zenoh.Config:
    """The Zenoh config for one process.

    listen / connect: endpoints such as ``"tcp/127.0.0.1:7447"``; when non-empty they replace
    the file's. config_file: optional JSON5 (or ``.yaml``) Zenoh config, applied before the
    flags. multicast: ``True``/``False`` forces multicast scouting on/off; ``None`` (default)
    means off unless the file enables it. mode: ``"peer"``, ``"client"`` or ``"router"``;
    ``None`` (default) means peer unless the file says otherwise.

    Raises ValueError with a one-line message for a bad file, endpoint or mode.
    """
    listen = list(listen or ())
    connect = list(connect or ())
    for ep in listen + connect:
        if not isinstance(ep, str) or "/" not in ep:
            raise ValueError(f"invalid zenoh endpoint {ep!r} (expected e.g. tcp/127.0.0.1:7447)")
    if mode is not None and mode not in ("peer", "client", "router"):
        raise ValueError(f"invalid zenoh mode {mode!r} (peer, client or router)")

    conf = _load_file(config_file) if config_file else zenoh.Config()
    builtin = zenoh.Config()

    # 1. project defaults where the file left a setting alone
    if mode is not None:
        _insert(conf, "mode", mode)
    elif _is_unset(conf, "mode"):
        _insert(conf, "mode", "peer")
    if multicast is not None:
        _insert(conf, "scouting/multicast/enabled", bool(multicast))
    elif _is_unset(conf, "scouting/multicast/enabled"):
        _insert(conf, "scouting/multicast/enabled", False)
    if _is_unset(conf, "connect/retry"):
        _insert(conf, "connect/retry", _CONNECT_RETRY)
    # 2./3. endpoints: flags win; without flags and without a file setting, listen nowhere
    if listen:
        _insert(conf, "listen/endpoints", listen)
    elif _is_unset(conf, "listen/endpoints", builtin.get_json("listen/endpoints")):
        effective_mode = json.loads(conf.get_json("mode")) or "peer"
        if effective_mode != "router":
            _insert(conf, "listen/endpoints", [])
    if connect:
        _insert(conf, "connect/endpoints", connect)
    return conf


def add_zenoh_args(parser: argparse.ArgumentParser, *, default_prefix: str = DEFAULT_PREFIX) -> None:
    """Add ``--listen``, ``--connect`` (both repeatable), ``--prefix`` and ``--zenoh-config``."""
    group = parser.add_argument_group("zenoh")
    group.add_argument(
        "--listen", action="append", default=[], metavar="ENDPOINT",
        help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    group.add_argument(
        "--connect", action="append", default=[], metavar="ENDPOINT",
        help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    group.add_argument(
        "--prefix", default=default_prefix, metavar="KEY",
        help=f"key expression prefix (default {default_prefix})",
    )
    group.add_argument(
        "--zenoh-config", default=None, metavar="FILE",
        help="Zenoh JSON5 config file, applied before --listen/--connect",
    )


def config_from_args(
    ns: argparse.Namespace,
    *,
    default_listen: Sequence[str] = (),
    default_connect: Sequence[str] = (),
) -> zenoh.Config:
    """The config for parsed :func:`add_zenoh_args` flags.

    ``default_listen`` / ``default_connect`` apply only when neither ``--listen``,
    ``--connect`` nor ``--zenoh-config`` was given (e.g. sim_robot listens on
    ``tcp/127.0.0.1:7447`` by default). Raises ValueError for unusable settings.
    """
    listen = list(getattr(ns, "listen", None) or [])
    connect = list(getattr(ns, "connect", None) or [])
    config_file = getattr(ns, "zenoh_config", None)
    if not listen and not connect and not config_file:
        listen, connect = list(default_listen), list(default_connect)
    return make_config(listen=listen, connect=connect, config_file=config_file)
