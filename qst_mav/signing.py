"""MAVLink 2 message signing as the specification intends, for every parser of one process.

pymavlink's ``MAVLink.check_signature`` stores a stream's timestamp before it compares the
signature (so one forged packet stamped 2^48-1 makes every later genuine packet "old"), keeps
stream timestamps per parser object (so a new parser, or a restarted process, accepts a
replay), and applies the one-minute rule against the parser's own send timestamp (0 on a
receive-only parser, so any old capture passes). :class:`Signing` replaces it:

* the HMAC is verified first; nothing changes unless it matches;
* stream timestamps, per (link id, system, component), are shared by every parser installed
  from the same object, so a replay from a new UDP port meets the stream it was captured from;
* they are persisted next to the key (``<key file>.<role>-streams.json``) at most once a second
  and on close, and loaded at start, so a restarted process rejects the previous session;
* a stream not seen before is accepted only with a timestamp no more than one minute behind
  the local clock (the specification's rule), the local clock being the later of the wall
  clock and the stored timestamp;
* a frame of a stream this process signs itself (its own frames sent back) is rejected;
* every rejection is counted by cause.

Timestamps are in 10 us units since 2015-01-01 00:00 UTC (the specification's epoch).
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import json
import os
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from qst_mav.errors import LinkError

EPOCH_2015_UNIX_S = 1420070400.0
TICKS_PER_S = 100_000
NEW_STREAM_WINDOW = 60 * TICKS_PER_S  # one minute, the specification's rule
MAX_STREAMS = 4096  # kept across restarts; beyond this the oldest are forgotten
_SAVE_PERIOD_S = 1.0
_TS = struct.Struct("<IH")


def timestamp_now(clock: Callable[[], float] = time.time) -> int:
    """The signing timestamp of the wall clock: 10 us units since 2015-01-01 UTC."""
    return int((max(clock(), EPOCH_2015_UNIX_S) - EPOCH_2015_UNIX_S) * TICKS_PER_S)


def streams_path(key_path: str | Path, role: str) -> Path:
    """Where a process of ``role`` (daemon, sitl, bridge) keeps its stream timestamps."""
    p = Path(key_path)
    return p.with_name(f"{p.name}.{role}-streams.json")


def load_key(path: str | Path) -> bytes:
    """The MAVLink 2 secret key of ``--signing-key FILE``: SHA-256 of the file's contents with
    surrounding whitespace stripped (as MAVProxy's ``signing setup`` derives one from a
    passphrase). Raises :class:`LinkError` naming the file if it cannot be read or is empty."""
    p = Path(path)
    try:
        data = p.read_bytes().strip()
    except OSError as exc:
        raise LinkError(f"signing key {p}: cannot read: {exc.strerror or exc}") from None
    if not data:
        raise LinkError(f"signing key {p}: the file is empty (after stripping whitespace)")
    return hashlib.sha256(data).digest()


def open_signing(path: str | Path, role: str) -> Signing:
    """The signing state of ``--signing-key FILE`` for a process of ``role`` (daemon, sitl,
    bridge): the key, and the stream timestamps kept next to it across restarts."""
    return Signing(load_key(path), streams_path(path, role))


@dataclass
class SigningCounters:
    accepted: int = 0
    bad_signature: int = 0
    replayed: int = 0  # not newer than the stream's last timestamp
    stale_stream: int = 0  # a new stream more than a minute behind the local clock
    reflected: int = 0  # our own signed frames sent back to us
    unsigned: int = 0

    @property
    def rejected(self) -> int:
        return (
            self.bad_signature + self.replayed + self.stale_stream + self.reflected + self.unsigned
        )


class Signing:
    """One secret key, the stream timestamps of every peer, and the local send timestamp.

    ``state_path`` ``None`` keeps everything in memory (tests, and a key given as bytes)."""

    def __init__(
        self,
        secret_key: bytes,
        state_path: Path | None = None,
        *,
        link_id: int = 0,
        clock: Callable[[], float] = time.time,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        if len(secret_key) != 32:
            raise ValueError("a MAVLink 2 signing key is 32 bytes")
        self.secret_key = secret_key
        self.state_path = state_path
        self.link_id = link_id
        self.clock = clock
        self.monotonic = monotonic
        self.counters = SigningCounters()
        self.streams: dict[tuple[int, int, int], int] = {}
        self.stored_local = 0
        self.save_error: str | None = None
        self._dirty = False
        self._next_save = 0.0
        self._mavs: list[Any] = []
        # the streams this process signs: a frame of one of them arriving is a reflection
        self.own_streams: set[tuple[int, int, int]] = set()
        self._failed = False
        if state_path is not None:
            self._load(state_path)

    @classmethod
    def from_key(cls, key: bytes | Signing | None) -> Signing | None:
        """A key given as bytes becomes an in-memory :class:`Signing`; an object is kept."""
        if key is None or isinstance(key, Signing):
            return key
        return cls(key)

    # ---- persistence ----

    def _load(self, path: Path) -> None:
        try:
            raw = json.loads(path.read_text(encoding="utf-8"))
            self.stored_local = int(raw.get("local", 0))
            for k, v in raw.get("streams", {}).items():
                link, sysid, comp = (int(x) for x in k.split(","))
                self.streams[(link, sysid, comp)] = int(v)
        except FileNotFoundError:
            return
        except (OSError, ValueError, TypeError, AttributeError) as exc:
            # A damaged file must not disable signing: start from the clock (the one-minute
            # rule still bounds what is accepted) and say so once.
            self.save_error = f"{path}: unreadable signing state ({exc}); starting afresh"
            self.streams.clear()

    def local_timestamp(self) -> int:
        """The later of the wall clock, the stored timestamp and what was last sent."""
        sent = max((m.signing.timestamp for m in self._mavs), default=0)
        return max(timestamp_now(self.clock), self.stored_local, sent)

    def save(self) -> None:
        """Write the state atomically (a temporary file renamed over the old one)."""
        if self.state_path is None:
            return
        self.stored_local = self.local_timestamp()
        if len(self.streams) > MAX_STREAMS:
            keep = sorted(self.streams.items(), key=lambda kv: kv[1])[-MAX_STREAMS:]
            self.streams = dict(keep)
        data = {
            "local": self.stored_local,
            "streams": {f"{a},{b},{c}": ts for (a, b, c), ts in self.streams.items()},
        }
        tmp = self.state_path.with_name(self.state_path.name + ".tmp")
        try:
            tmp.write_text(json.dumps(data), encoding="utf-8")
            os.replace(tmp, self.state_path)
            self.save_error = None
        except OSError as exc:
            self.save_error = f"{self.state_path}: cannot save signing state: {exc.strerror}"
            with contextlib.suppress(OSError):
                tmp.unlink()
        self._dirty = False

    def housekeeping(self) -> None:
        """Call now and then (at least once a second): saves if something changed and keeps
        the send timestamp from falling behind the wall clock."""
        now = self.monotonic()
        if now < self._next_save:
            return
        self._next_save = now + _SAVE_PERIOD_S
        wall = timestamp_now(self.clock)
        for m in self._mavs:
            if m.signing.timestamp < wall:
                m.signing.timestamp = wall
        if self._dirty:
            self.save()

    # ---- parsers ----

    def install(self, mav: Any, *, sign_outgoing: bool = True) -> None:
        """Make ``mav`` (a pymavlink ``MAVLink``) sign with this key and check with this
        state; unsigned and badly signed messages become BAD_DATA (robust parsing)."""
        s = mav.signing
        s.secret_key = self.secret_key
        s.sign_outgoing = sign_outgoing
        s.link_id = self.link_id
        s.timestamp = self.local_timestamp() + 1
        s.allow_unsigned_callback = self._unsigned
        mav.check_signature = self._checker()
        if sign_outgoing:
            self._mavs.append(mav)
            self.own_streams.add((self.link_id, mav.srcSystem, mav.srcComponent))

    def _unsigned(self, _mav: Any, _msg_id: int) -> bool:
        # pymavlink calls this for unsigned messages and again after a failed check; the
        # check has counted its own cause already.
        if self._failed:
            self._failed = False
        else:
            self.counters.unsigned += 1
        return False

    def _checker(self) -> Callable[[bytearray, int, int], bool]:
        def check(msgbuf: bytearray, src_system: int, src_component: int) -> bool:
            return self.check(msgbuf, src_system, src_component)

        return check

    def check(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        """Verify one signed frame (the whole packet, signature block last)."""
        digest = hashlib.sha256(self.secret_key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
            self.counters.bad_signature += 1
            self._failed = True
            return False
        low, high = _TS.unpack_from(msgbuf, len(msgbuf) - 12)
        ts = low + (high << 32)
        key = (msgbuf[-13], src_system, src_component)
        if key in self.own_streams:
            self.counters.reflected += 1
            self._failed = True
            return False
        last = self.streams.get(key)
        if last is not None:
            if ts <= last:
                self.counters.replayed += 1
                self._failed = True
                return False
        elif ts + NEW_STREAM_WINDOW < self.local_timestamp():
            self.counters.stale_stream += 1
            self._failed = True
            return False
        self.streams[key] = ts
        self._dirty = True
        self.counters.accepted += 1
        return True

    def close(self) -> None:
        self.save()
