"""The handshake before Dask's client: is there a Dask scheduler at ``--scheduler``?

Dask's client trusts the peer: the first 8 bytes it reads are a frame length it allocates
(an HTTP or SSH banner, or random bytes, ask for exabytes: ``ArrayMemoryError``), 8 zero
bytes give ``struct.error``, a peer that accepts and says nothing hangs it, and ``tls://``
without a TLS configuration or ``ucx://`` give tracebacks. :func:`probe_scheduler` goes
first, with a plain socket (or TLS, with Dask's own security settings), a time limit on the
connection and the read, and a read of at most :data:`MAX_HANDSHAKE_BYTES`:

* the address must be ``tcp://HOST:PORT`` or ``tls://HOST:PORT`` (a bare ``HOST:PORT`` is
  tcp, as in Dask); any other scheme is one line;
* a Dask scheduler speaks first: its handshake is one TCP comm frame, an 8-byte
  little-endian length followed by that many bytes, which start with a frame count and the
  frames' 8-byte lengths (``distributed.protocol.utils.pack_frames``). Silence until the
  time limit, a closed connection, text (a banner), or a length or frame table that does
  not add up is one line naming the address and what was found there.
"""

from __future__ import annotations

import socket
import ssl
import struct
import time
from dataclasses import dataclass

from ..errors import InputError, import_extra

__all__ = ["MAX_HANDSHAKE_BYTES", "SchedulerAddress", "parse_address", "probe_scheduler"]

#: Most bytes read from the peer (a scheduler's handshake is a few hundred).
MAX_HANDSHAKE_BYTES = 64 * 1024
#: Most frames a handshake's frame table may announce.
MAX_FRAMES = 64


@dataclass(frozen=True)
class SchedulerAddress:
    """``scheme://host:port`` of ``--scheduler``, parsed."""

    text: str
    scheme: str
    host: str
    port: int


def _fail(address: str, what: str) -> InputError:
    return InputError(f"scheduler {address}: {what}")


def parse_address(address: str) -> SchedulerAddress:
    """The scheme, host and port of ``address``, or one line saying what is wrong."""
    scheme, sep, rest = address.partition("://")
    if not sep:
        scheme, rest = "tcp", address
    if scheme not in ("tcp", "tls"):
        raise _fail(address, f"the scheme {scheme}:// is not supported (fleet connects with "
                             "tcp:// or tls://)")
    host, colon, port_text = rest.rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if not colon or not host or not port_text.isdigit() or not 0 < int(port_text) < 65536:
        raise _fail(address, "not an address of the form tcp://HOST:PORT")
    return SchedulerAddress(address, scheme, host, int(port_text))


def _tls_context(addr: SchedulerAddress) -> ssl.SSLContext:
    """The client TLS context of Dask's configuration (``distributed.comm.tls.*``)."""
    security = import_extra("distributed.security", "fleet", "fleet", "Dask")
    try:
        ctx = security.Security().get_connection_args("client").get("ssl_context")
    except (OSError, ValueError, ssl.SSLError) as exc:
        raise _fail(addr.text, f"the TLS configuration cannot be used: {exc}") from None
    if ctx is None:
        raise _fail(addr.text, "tls:// needs a TLS configuration (Dask's "
                               "distributed.comm.tls.ca-file, .client.cert, .client.key); "
                               "none is set")
    return ctx  # type: ignore[no-any-return]


def _shown(data: bytes) -> str:
    """What the peer sent, for a message: text as text, else its first bytes in hex."""
    head = data[:40]
    if head and all(32 <= b < 127 or b in (9, 10, 13) for b in head):
        return f"text {head.decode('ascii').strip()!r} (not a Dask scheduler)"
    return f"{len(data)} bytes starting {head[:16].hex(' ')} (not a Dask comm frame)"


def _judge(data: bytes) -> str | None:
    """Why ``data`` (what the peer sent first, complete or cut at the cap) is not a Dask
    handshake frame; None if it is."""
    if _shown(data).startswith("text"):
        return f"it sent {_shown(data)}"
    (length,) = struct.unpack_from("<Q", data)
    if not 16 <= length <= MAX_HANDSHAKE_BYTES - 8:
        return f"it sent {_shown(data)}: a frame of {length} bytes"
    body = data[8:8 + length]
    (n,) = struct.unpack_from("<Q", body)
    if not 1 <= n <= MAX_FRAMES or 8 * (n + 1) > length:
        return f"it sent {_shown(data)}: a frame table of {n} frames"
    sizes = struct.unpack_from(f"<{n}Q", body, 8)
    if sum(sizes) < length - 8 * (n + 1):
        return f"it sent {_shown(data)}: frames that do not fill it"
    return None


def _read_first(sock: socket.socket, deadline: float) -> tuple[bytes, bool]:
    """What the peer sends first: until a whole frame (its length says), EOF, the cap or
    the deadline; and whether the peer closed the connection."""
    data = b""
    want = 8
    while len(data) < want:
        left = deadline - time.monotonic()
        if left <= 0:
            break
        sock.settimeout(left)
        try:
            chunk = sock.recv(min(65536, MAX_HANDSHAKE_BYTES - len(data)))
        except TimeoutError:
            break
        if not chunk:
            return data, True
        data += chunk
        if len(data) >= 8 and want == 8:
            (length,) = struct.unpack_from("<Q", data)
            want = min(8 + length, MAX_HANDSHAKE_BYTES) if length >= 16 else 8
            if want == 8:
                break
    return data, False


def probe_scheduler(address: str, timeout: float) -> None:
    """Refuse, with one line naming ``address``, anything there that is not a Dask
    scheduler (see the module docstring); return when it may be one. At most ``timeout``
    seconds for the connection and as much for the first words."""
    addr = parse_address(address)
    ctx = _tls_context(addr) if addr.scheme == "tls" else None
    try:
        raw = socket.create_connection((addr.host, addr.port), timeout=timeout)
    except TimeoutError:
        raise _fail(address, f"cannot connect: no connection within {timeout:g} s "
                             "(--connect-timeout)") from None
    except OSError as exc:
        raise _fail(address, f"cannot connect: {exc.strerror or exc}") from None
    with raw:
        try:
            sock = ctx.wrap_socket(raw, server_hostname=addr.host) if ctx else raw
            data, closed = _read_first(sock, time.monotonic() + timeout)
        except (ssl.SSLError, OSError) as exc:
            what = "the TLS handshake failed" if ctx else "the connection failed"
            raise _fail(address, f"{what}: {exc}") from None
    if not data and closed:
        raise _fail(address, "the peer closed the connection without a word (not a Dask "
                             "scheduler)")
    if not data:
        raise _fail(address, f"connected, but nothing came within {timeout:g} s (a Dask "
                             "scheduler speaks first; --connect-timeout)")
    if len(data) < 16:
        raise _fail(address, f"it sent {_shown(data)}: only {len(data)} bytes came")
    why = _judge(data)
    if why is not None:
        raise _fail(address, why)
