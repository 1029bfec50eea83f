"""Zenoh configuration from command-line flags, in the style of zenoh's own examples.

Every process takes the same flags (``-m``, ``-e``, ``-l``, ``-c``, ``--cfg``, the TLS
files): ``add_zenoh_arguments`` adds them, ``zenoh_config`` turns them into a Config,
``make_config`` builds one in code. Multicast scouting is off unless asked for, even when
a config file enables it (docs/presence.md says why)."""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import zenoh

from swarm.wire import errors

DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"
MODES = ("peer", "client", "router")


class ConfigError(errors.ActionableError, ValueError):
    """A zenoh setting that zenoh refused; the message names the key (a usage error)."""

    exit_code = 2


@dataclass(frozen=True)
class TlsFiles:
    """A process's TLS files: the CA it trusts, and its own certificate and private key.

    With a certificate, mutual TLS is on (``enable_mtls``): a router then refuses any
    client that shows no certificate signed by ``ca``, and a client proves who it is.
    """

    ca: Path | None = None
    cert: Path | None = None
    key: Path | None = None

    def settings(self) -> list[tuple[str, str]]:
        """(zenoh key, JSON5 value) pairs; ConfigError for a missing file or a lone half."""
        if (self.cert is None) != (self.key is None):
            raise ConfigError("--tls-cert and --tls-key go together (a certificate and its key)")
        if self.cert is not None and self.ca is None:
            raise ConfigError("--tls-cert needs --tls-ca (the CA that checks the other side)")
        for flag, path in (
            ("--tls-ca", self.ca),
            ("--tls-cert", self.cert),
            ("--tls-key", self.key),
        ):
            if path is not None and not Path(path).is_file():
                raise ConfigError(
                    f"{flag}: no such file {str(path)!r} (make them with swarm certs)"
                )
        tls = "transport/link/tls"
        out: list[tuple[str, str]] = []
        if self.ca is not None:
            out.append((f"{tls}/root_ca_certificate", json.dumps(str(self.ca))))
        if self.cert is not None and self.key is not None:
            for side in ("listen", "connect"):
                out.append((f"{tls}/{side}_certificate", json.dumps(str(self.cert))))
                out.append((f"{tls}/{side}_private_key", json.dumps(str(self.key))))
            out.append((f"{tls}/enable_mtls", "true"))
        return out


def parse_cfg_item(text: str) -> tuple[str, str]:
    """``KEY:VALUE`` -> (key, JSON5 value text); argparse ``type`` for ``--cfg``.

    The key is split at the first ':' (zenoh keys have none; values may, as in
    ``connect/endpoints:["tcp/127.0.0.1:7447"]``). zenoh checks the key and the value here,
    so a bad one is a usage error with the fix, before anything starts.
    """
    key, sep, value = text.partition(":")
    if not sep or not key or not value:
        raise argparse.ArgumentTypeError(
            f"expected KEY:VALUE with a JSON5 value (e.g. 'transport/link/tx/lease:2000'), "
            f"got {text!r}"
        )
    key = key.strip("/")
    try:
        zenoh.Config().insert_json5(key, value)
    except Exception as exc:  # zenoh.ZError: unknown key, or a value that is not JSON5
        raise argparse.ArgumentTypeError(
            errors.zenoh_setting_message(key, value, str(exc), flag="")
        ) from None
    return key, value


def make_config(
    mode: str | None = "client",
    connect: Iterable[str] = (),
    listen: Iterable[str] = (),
    *,
    file: str | Path | None = None,
    multicast_scouting: bool = False,
    shared_memory: bool | None = None,
    extra: Mapping[str, Any] | None = None,
    cfg: Sequence[tuple[str, str]] = (),
    tls: TlsFiles | None = None,
) -> zenoh.Config:
    """A zenoh.Config: ``file`` first, then the arguments, then ``extra``, then ``cfg``.

    ``mode=None`` and empty endpoint lists leave the file's (or zenoh's) settings alone.
    ``shared_memory=False`` makes same-machine processes behave like a network (tests);
    None keeps zenoh's choice. ``extra`` maps keys to Python values (JSON-encoded);
    ``cfg`` holds (key, JSON5 text) pairs as ``--cfg`` gives them. ``tls`` sets the TLS
    files (before ``extra`` and ``cfg``, which can still override them).
    """
    if file is not None:
        try:
            conf = zenoh.Config.from_file(str(file))
        except Exception as exc:  # zenoh.ZError, or OSError text inside it
            reason = errors.strip_rust(str(exc))
            raise ConfigError(f"cannot read zenoh config file {str(file)!r}: {reason}") from None
    else:
        conf = zenoh.Config()
    settings: list[tuple[str, str]] = []
    if mode is not None:
        if mode not in MODES:
            raise ConfigError(f"mode must be one of {MODES}, got {mode!r}")
        settings.append(("mode", json.dumps(mode)))
    connect, listen = list(connect), list(listen)
    if connect:
        settings.append(("connect/endpoints", json.dumps(connect)))
    if listen:
        settings.append(("listen/endpoints", json.dumps(listen)))
    settings.append(("scouting/multicast/enabled", json.dumps(bool(multicast_scouting))))
    if not multicast_scouting:
        settings.append(("scouting/delay", "0"))
    if shared_memory is not None:
        settings.append(("transport/shared_memory/enabled", json.dumps(bool(shared_memory))))
    if tls is not None:
        settings.extend(tls.settings())
    if file is None:  # a config file's own transport settings are respected
        from swarm.wire.presence import LIVENESS_SETTINGS  # a hung peer noticed within ~1 s

        for key, value in LIVENESS_SETTINGS.items():
            settings.append((key, json.dumps(value)))
    for key, value in (extra or {}).items():
        settings.append((key, json.dumps(value)))
    given = len(settings)  # the settings before this index come from flags, not --cfg
    settings.extend(cfg)
    for i, (key, value) in enumerate(settings):
        try:
            conf.insert_json5(key, value)
        except Exception as exc:  # zenoh.ZError: unknown key, bad value
            flag = "--cfg" if i >= given else "zenoh setting"
            raise ConfigError(errors.zenoh_setting_message(key, value, str(exc), flag)) from None
    return conf


def add_zenoh_arguments(
    parser: argparse.ArgumentParser,
    *,
    default_mode: str = "client",
    default_connect: Sequence[str] = (DEFAULT_ROUTER_ENDPOINT,),
    default_listen: Sequence[str] = (),
    mode_flag: bool = True,
) -> argparse._ArgumentGroup:
    """Add the standard zenoh flags; ``zenoh_config(args)`` turns them into a Config.

    The defaults apply only when neither the flag nor ``-c FILE`` is given (a file's own
    endpoints are not overridden by ours). ``mode_flag=False`` hides ``-m`` for programs
    whose mode is fixed (the router).
    """
    group = parser.add_argument_group("zenoh")
    if mode_flag:
        group.add_argument(
            "-m",
            "--mode",
            choices=MODES,
            help=f"session mode (default: {default_mode})",
        )
    group.add_argument(
        "-e",
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="endpoint to connect to, repeatable "
        f"(default: {', '.join(default_connect) or 'none'})",
    )
    group.add_argument(
        "-l",
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=f"endpoint to listen on, repeatable (default: {', '.join(default_listen) or 'none'})",
    )
    group.add_argument("-c", "--config", type=Path, metavar="FILE", help="zenoh JSON5 config file")
    group.add_argument(
        "--cfg",
        action="append",
        type=parse_cfg_item,
        default=[],
        metavar="KEY:VALUE",
        help="set one zenoh config key to a JSON5 value, repeatable, applied last "
        "(e.g. --cfg transport/link/tx/lease:2000)",
    )
    scouting = group.add_mutually_exclusive_group()
    scouting.add_argument(
        "--multicast-scouting",
        dest="multicast_scouting",
        action="store_true",
        default=False,
        help="enable multicast scouting (off by default, even if the config file enables it)",
    )
    scouting.add_argument(
        "--no-multicast-scouting",
        dest="multicast_scouting",
        action="store_false",
        help="disable multicast scouting (the default; accepted for zenoh compatibility)",
    )
    group.add_argument(
        "--no-shm",
        action="store_true",
        help="disable shared-memory transport (same-machine processes then behave like a network)",
    )
    group.add_argument(
        "--tls-ca",
        type=Path,
        metavar="FILE",
        help="TLS: the CA certificate (PEM) the other side's certificate must be signed by",
    )
    group.add_argument(
        "--tls-cert",
        type=Path,
        metavar="FILE",
        help="TLS: this process's certificate (PEM), for mutual authentication; with --tls-key",
    )
    group.add_argument(
        "--tls-key", type=Path, metavar="FILE", help="TLS: this process's private key (PEM)"
    )
    parser.set_defaults(
        zenoh_default_mode=default_mode,
        zenoh_default_connect=list(default_connect),
        zenoh_default_listen=list(default_listen),
    )
    return group


def zenoh_config(args: argparse.Namespace) -> zenoh.Config:
    """The zenoh.Config of flags added by add_zenoh_arguments."""
    file = args.config
    # Without a -m flag the program's mode is fixed (the router), config file or not.
    mode = args.mode if hasattr(args, "mode") else args.zenoh_default_mode
    connect, listen = args.connect, args.listen
    if file is None:
        mode = mode or args.zenoh_default_mode
        connect = connect or args.zenoh_default_connect
        listen = listen or args.zenoh_default_listen
    return make_config(
        mode=mode,
        connect=connect or (),
        listen=listen or (),
        file=file,
        multicast_scouting=args.multicast_scouting,
        shared_memory=False if args.no_shm else None,
        cfg=args.cfg,
        tls=tls_files(args),
    )


def tls_files(args: argparse.Namespace) -> TlsFiles | None:
    """The TLS files of ``--tls-ca/--tls-cert/--tls-key``, or None when none is given."""
    files = TlsFiles(
        getattr(args, "tls_ca", None),
        getattr(args, "tls_cert", None),
        getattr(args, "tls_key", None),
    )
    return None if files == TlsFiles() else files


def config_value(conf: zenoh.Config, key: str) -> Any:
    """The JSON value of one key of ``conf``; None when it cannot be read."""
    try:
        return json.loads(conf.get_json(key))
    except Exception:  # an unreadable key is left out of a message, not fatal
        return None


def describe_config(conf: zenoh.Config) -> str:
    """``mode=client connect=[...] listen=[...]``, for log lines."""
    get = partial(config_value, conf)
    mode = get("mode") or "peer"
    listen = get("listen/endpoints")
    if isinstance(listen, dict):  # zenoh's per-mode default
        listen = listen.get(mode, [])
    return f"mode={mode} connect={get('connect/endpoints') or []} listen={listen or []}"
