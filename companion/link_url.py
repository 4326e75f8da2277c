"""MAVLink connection strings, as MAVSDK's: ``udpin://HOST:PORT``, ``udpout://HOST:PORT``
(``?bind=[HOST:]PORT``), ``tcpin://``, ``tcpout://``, ``serial:///dev/ttyX[:BAUD]``, ``pty://``;
the legacy ``udp://:PORT`` means udpin. :func:`parse_connection` → :class:`Endpoint`, or a
ValueError that names the string and lists what is allowed (companion.link opens it).
"""

from __future__ import annotations

from dataclasses import dataclass
from urllib.parse import parse_qs

DEFAULT_SERIAL_BAUD = 921600
_KINDS = ("udpin", "udpout", "tcpin", "tcpout", "serial", "pty")
_ALLOWED_HELP = ("udpin://HOST:PORT, udpout://HOST:PORT[?bind=[HOST:]PORT], tcpin://HOST:PORT, "
                 "tcpout://HOST:PORT, serial:///dev/ttyX[:BAUD], pty://, legacy udp://[HOST]:PORT (= udpin), "
                 "tcp://HOST:PORT (= tcpout)")
# Stream transports: drop frames instead of letting the write buffer grow without bound.


@dataclass(frozen=True)
class Endpoint:
    """A parsed connection string."""

    kind: str                      # one of udpin, udpout, tcpin, tcpout, serial, pty
    url: str
    host: str | None = None
    port: int | None = None
    device: str | None = None      # serial device path
    baud: int | None = None
    bind_host: str | None = None   # udpout: local address to bind (None: any, ephemeral port)
    bind_port: int | None = None


def _bad(url: str, why: str) -> ValueError:
    return ValueError(f"bad MAVLink connection string {url!r}: {why}; allowed: {_ALLOWED_HELP}")


def _parse_port(url: str, text: str, allow_zero: bool) -> int:
    try:
        port = int(text)
    except ValueError:
        raise _bad(url, f"port {text!r} is not an integer") from None
    lo = 0 if allow_zero else 1
    if not lo <= port <= 65535:
        raise _bad(url, f"port {port} out of range {lo}..65535")
    return port


def _split_host_port(url: str, rest: str, default_host: str | None, allow_zero: bool) -> tuple[str, int]:
    if ":" not in rest:
        raise _bad(url, "expected HOST:PORT")
    host, _, port_s = rest.rpartition(":")
    host = host.strip("[]")
    if not host:
        if default_host is None:
            raise _bad(url, "a host is required")
        host = default_host
    return host, _parse_port(url, port_s, allow_zero)


def parse_connection(url: str) -> Endpoint:
    """Parse a MAVSDK-style connection string; raise ValueError naming it and what is allowed.

    Port 0 is allowed for the listening kinds (udpin, tcpin): the OS picks a free port,
    available afterwards as ``link.local_address``.
    """
    if not isinstance(url, str) or "://" not in url:
        raise _bad(str(url), "expected SCHEME://...")
    scheme, _, rest = url.partition("://")
    scheme = scheme.lower()
    query = {}
    if "?" in rest:
        rest, _, q = rest.partition("?")
        query = {k: v[-1] for k, v in parse_qs(q, keep_blank_values=True).items()}
    if scheme == "udp":      # MAVSDK's legacy form: udp://[HOST]:PORT listens
        scheme = "udpin"
    elif scheme == "tcp":    # MAVSDK's legacy form: tcp://HOST:PORT connects
        scheme = "tcpout"
    if scheme not in _KINDS:
        raise _bad(url, f"unknown scheme {scheme!r}")
    unknown = set(query) - ({"bind"} if scheme == "udpout" else set())
    if unknown:
        raise _bad(url, f"unknown option(s) {sorted(unknown)}")
    if scheme == "pty":
        if rest:
            raise _bad(url, "pty:// takes no path")
        return Endpoint("pty", url)
    if scheme == "serial":
        if not rest.startswith("/"):
            raise _bad(url, "expected an absolute device path, serial:///dev/ttyX:BAUD")
        device, baud = rest, DEFAULT_SERIAL_BAUD
        if ":" in rest:
            device, _, baud_s = rest.rpartition(":")
            try:
                baud = int(baud_s)
            except ValueError:
                raise _bad(url, f"baud {baud_s!r} is not an integer") from None
            if not 50 <= baud <= 20_000_000:
                raise _bad(url, f"baud {baud} out of range 50..20000000")
        if device in ("", "/"):
            raise _bad(url, "empty device path")
        return Endpoint("serial", url, device=device, baud=baud)
    listening = scheme in ("udpin", "tcpin")
    host, port = _split_host_port(url, rest, "0.0.0.0" if listening else None, allow_zero=listening)
    bind_host = bind_port = None
    if "bind" in query:
        b = query["bind"]
        if ":" in b:
            bind_host, bind_port = _split_host_port(url, b, "0.0.0.0", allow_zero=True)
        else:
            bind_host, bind_port = "0.0.0.0", _parse_port(url, b, allow_zero=True)
    return Endpoint(scheme, url, host=host, port=port, bind_host=bind_host, bind_port=bind_port)
