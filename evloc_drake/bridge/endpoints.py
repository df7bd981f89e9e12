"""Checks of the bridge's endpoints before anything is opened, so that a user error is one line.

:func:`check_endpoints` refuses a malformed ``--can`` / ``--mavlink`` string, an unknown python-can
interface, a ``remote:`` CAN server that refuses the connection and a listening MAVLink port already
in use, each with a :class:`~evloc_drake.validation.ConfigError` naming the endpoint and what to do.
:func:`explain` turns an error raised while the links open (e.g. a ``tcp:`` MAVLink peer that is
not there, a SocketCAN device that does not exist) into the same kind of one-line error.
"""
from __future__ import annotations

import errno
import socket
from urllib.parse import urlparse

from evloc_drake.validation import ConfigError

CAN_EXAMPLES = "e.g. remote:ws://127.0.0.1:54701/, virtual:evloc, socketcan:can0"
MAV_EXAMPLES = "e.g. udpin:127.0.0.1:14550, udpout:127.0.0.1:14550, tcp:127.0.0.1:5760"


def _host_port(text: str, what: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f"{what}: expected HOST:PORT with a port in 1..65535 ({MAV_EXAMPLES})")
    return host, int(port)


def check_can(spec: str, *, connect_timeout: float = 2.0) -> None:
    """``INTERFACE:CHANNEL`` well formed, the interface known to python-can, a remote server up."""
    import can
    interface, sep, channel = str(spec).partition(":")
    if not sep or not interface:
        raise ConfigError(f"--can {spec!r} is not INTERFACE:CHANNEL ({CAN_EXAMPLES})")
    if interface not in can.interfaces.VALID_INTERFACES:
        raise ConfigError(f"--can {spec!r}: python-can has no interface {interface!r} "
                          f"({CAN_EXAMPLES})")
    if interface == "remote":
        u = urlparse(channel)
        if u.scheme not in ("ws", "wss") or not u.hostname or not u.port:
            raise ConfigError(f"--can {spec!r}: a remote channel is ws://HOST:PORT/ ({CAN_EXAMPLES})")
        try:
            socket.create_connection((u.hostname, u.port), connect_timeout).close()
        except OSError as e:
            raise ConfigError(
                f"--can {spec!r}: cannot reach the CAN server at {u.hostname}:{u.port} ({_why(e)}); "
                f"start it first: python -m can_remote -i virtual -c nxt -H {u.hostname} -p {u.port}"
            ) from None


def check_mavlink(url: str) -> None:
    """Scheme allowed (network only), HOST:PORT well formed, a listening port free."""
    from evloc_drake.bridge.mavlink import ALLOWED_SCHEMES
    url = str(url)
    if not url.startswith(ALLOWED_SCHEMES):
        raise ConfigError(f"--mavlink {url!r}: use one of {', '.join(ALLOWED_SCHEMES)} "
                          f"(network endpoints only; {MAV_EXAMPLES})")
    scheme, _, rest = url.partition(":")
    host, port = _host_port(rest, f"--mavlink {url!r}")
    if scheme == "tcp":
        try:
            socket.create_connection((host, port), 2.0).close()
        except OSError as e:
            raise ConfigError(f"--mavlink {url!r}: cannot connect to {host}:{port} ({_why(e)}); "
                              "start the MAVLink peer first, or listen with tcpin:/udpin:") from None
    if scheme in ("udpin", "tcpin"):
        kind = socket.SOCK_DGRAM if scheme == "udpin" else socket.SOCK_STREAM
        # no SO_REUSEADDR: a port another socket holds (even with it) is refused, not shared
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind((host, port))
            except OSError as e:
                raise ConfigError(in_use_message(f"--mavlink {url!r}", host, port, e)) from None


def in_use_message(what: str, host: str, port: int, e: OSError) -> str:
    if e.errno == errno.EADDRINUSE:
        return (f"{what}: port {port} on {host} is already in use (another bridge or emulator "
                f"still running?); stop it or choose another port")
    return f"{what}: cannot listen on {host}:{port} ({_why(e)}); choose another address or port"


def check_endpoints(can_spec=None, mavlink=None) -> None:
    """Both checks; a ``tcp:`` MAVLink peer and a ``remote:`` CAN server get one probe connection."""
    if isinstance(can_spec, str):
        check_can(can_spec)
    if isinstance(mavlink, str):
        check_mavlink(mavlink)


def explain(exc: BaseException, can_spec=None, mavlink=None) -> ConfigError | None:
    """A one-line ConfigError for ``exc`` raised while the links opened, or None if not a link error."""
    import can
    text = " ".join(str(exc).split()) or type(exc).__name__
    if isinstance(exc, can.CanError):
        return ConfigError(f"--can {can_spec!r}: {text}; check the interface and channel ({CAN_EXAMPLES})")
    if isinstance(exc, ValueError) and ("CAN endpoint" in text or "MAVLink endpoint" in text
                                        or "not supported over the bridge" in text):
        return ConfigError(text)
    if isinstance(exc, OSError):
        if mavlink and str(mavlink).startswith("tcp:") and exc.errno == errno.ECONNREFUSED:
            return ConfigError(f"--mavlink {mavlink!r}: connection refused; start the MAVLink peer "
                               "first, or listen with tcpin:/udpin:")
        if mavlink and exc.errno == errno.EADDRINUSE:
            host, port = _host_port(str(mavlink).partition(":")[2], f"--mavlink {mavlink!r}")
            return ConfigError(in_use_message(f"--mavlink {mavlink!r}", host, port, exc))
        where = f"--can {can_spec!r}" if can_spec else f"--mavlink {mavlink!r}"
        return ConfigError(f"{where}: {text}; check that the device or server is up")
    return None


def _why(e: OSError) -> str:
    if e.errno == errno.ECONNREFUSED:
        return "connection refused"
    if isinstance(e, socket.timeout):
        return "timed out"
    return e.strerror or str(e)
