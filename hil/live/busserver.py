"""The local emulated medium: a bus process that applies the timing model to the frames it carries.

Clients (nodes, python-can tools) connect to its Unix socket. A frame a client sends is queued on the
`Medium` at its arrival time (when the client sent it); the medium carries one frame at a time,
lowest identifier first, at the configured bitrate; at end-of-frame time the frame goes to every
client (the sender gets an echo marked "own"), timestamped with its model end time. While a frame is
on the wire the clients' sockets are not watched: what they send meanwhile is read, with its send
time, when the frame ends. The process sets its timer for a frame's end a little before it
(`WakeAdvance`: the lower quartile of its recent wake-ups' lateness) and waits out the rest on the
CPU, so that deliveries are not as late as the machine's wake-ups. The server measures how late
each delivery is against the model (the timing error) and keeps the bus statistics. It sends
nothing off the machine: the socket is a file.

The loop's per-frame work runs compiled (`Medium.serve`, hil/core/_cmedium.c, docs/compiled-core.md):
it comes back here to accept or drop a client and for control records; with a bridge the same loop
runs in Python. A client has at most TX_QUEUE frames waiting for the bus (its transmit queue).
"""

from __future__ import annotations

import fcntl
import json
import math
import os
import select
import signal
import socket
import threading
import time
from pathlib import Path

import can

from hil.core._cmedium import Ring
from hil.core.faults import FaultInjector, bus_faults
from hil.core.medium import Medium, hex_counts
from hil.core.timing import max_frame_bits
from hil.live.busopen import Loopbacks
from hil.live.realtime import WakeAdvance, freeze_heap, raise_priority, tighten_timer_slack
from hil.live.startgate import StartError, StartSignal
from hil.live.wire import (
    FILTER,
    FLAG_EXTENDED,
    OP_ADD_FILTER,
    OP_CLEAR_FILTERS,
    OP_ECHO,
    OP_RING,
    RECORD,
    RING,
    bus_info,
    bus_running,
    control,
    socket_path,
    unpack,
    unpack_control,
)
from hil.results.percentiles import Histogram


def open_bridge(spec: str, bitrate: float):
    interface, sep, channel = spec.partition(":")
    if not sep or not interface or not channel:
        raise RuntimeError(f"--bridge wants INTERFACE:CHANNEL (e.g. socketcan:vcan0), got {spec!r}")
    # SocketCAN: without CAN_RAW_RECV_OWN_MSGS the kernel never hands the bridge its own mirrored
    # frames, and still gives them to every other socket on the host (candump, a master on vcan0)
    own = {"receive_own_messages": False} if interface == "socketcan" else {}
    try:
        bus = can.Bus(interface=interface, channel=channel, bitrate=int(bitrate), **own)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise RuntimeError(f"cannot open the bridge bus {spec}: {exc}") from exc
    try:
        if bus.fileno() < 0:
            raise NotImplementedError
    except (NotImplementedError, AttributeError):
        bus.shutdown()
        raise RuntimeError(f"the bridge bus {spec} has no file descriptor to wait on (use socketcan or hil)") from None
    return bus


MAX_CLIENTS = 128  # clients on one bus at a time (hil/core/_cmedium.c polls at most 129 readers)
OUTBOX_LIMIT = 24 * 200_000  # bytes: ~1 minute of a busy bus per client
# A client's transmit queue, as a CAN controller's (with the host's queue in front of it): at most
# this many of its frames wait for the bus (or are on the wire). Beyond, the bus stops reading its
# socket until one has gone out; what it sends meanwhile waits in the socket, whose buffer fills, and
# its `send` then waits and times out (CanOperationError, as python-can's interfaces do). The frame
# that enters the queue then arrives when the room came (the end of the client's frame that made it).
TX_QUEUE = 64
RECORD_SIZE = RECORD.size
# A client's delivery ring (hil.live.wire, OP_RING): its records in shared memory, as many as an
# outbox holds (a power of two); 6 MB of memory a client, used as far as the ring has gone round.
RING_RECORDS = 1 << 18
COMPILED_SLICE = 0.05  # s: the compiled loop returns this often (hil bus --report, stop, the deadline)
# A client's frame arrives on the medium when the client sent it (its record's timestamp), not when
# this process got round to reading it: a bus process that wakes late then shows that lateness as
# timing error instead of shifting the frame. Stamps older than this, or than two of the longest
# frames on a slow bus (frames sent while one is on the wire are read when it ends), or in the future
# or absent, are not trusted: the time of reading is used.
ARRIVAL_WINDOW = 0.1


class Client:
    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.fd = sock.fileno()  # the compiled medium's delivery writes to it (Medium.deliver)
        self.ring: Ring | None = None  # ... or to its delivery ring, once it has one (OP_RING)
        self.buffer = b""
        self.outbox = bytearray()  # records the socket could not take yet, in order
        self.dropped = 0
        self.filters: list[tuple[int, int, bool, bool]] = []  # can_id, mask, check extended, extended
        self.echo = True
        self.last_arrival = -math.inf  # a client's frames arrive in the order it sent them (its TX FIFO)
        self.held = False  # its transmit queue is full: its socket is not read (TX_QUEUE)


class BusServer:
    def __init__(self, channel: str, bitrate: float, path: Path | None = None,
                 window: tuple[float, float] | None = None, bridge=None, faults: FaultInjector | None = None) -> None:
        self.channel = channel
        # a python-can bus (SocketCAN vcan0, ...) that mirrors this medium: frames carried here are sent
        # there at their end-of-frame time; frames from there are arbitrated and carried here
        self.bridge = bridge
        self._bridge_loopbacks = Loopbacks()  # what the bridged bus hands back of our own (udp_multicast)
        self.bridged_in = 0
        self.bridged_out = 0
        self.bridge_error: str | None = None
        self.dropped_by_gone_clients = 0
        self.window = window  # (start, end) on CLOCK_MONOTONIC: bus load and frames counted inside it
        self.window_busy = 0.0
        self.window_frames = 0
        self.medium = Medium(channel, bitrate, faults)  # faults: injected by the medium (hil.core.faults)
        self.arrival_window = max(ARRIVAL_WINDOW, 2 * max_frame_bits(8, is_extended=True) / bitrate)
        self.wake_advance = WakeAdvance()  # the timer for a frame's end is set this much before it
        self.end_wait = 0.0  # s spent on the CPU waiting for frames' ends after an early wake-up
        self.path = Path(path) if path else socket_path(channel)
        self.clients: list[Client] = []  # what the bus delivers to
        # what it reads from: the clients, and those whose sockets failed for writing (they went away)
        # until their socket ends: what they sent before they went is still carried
        self.readers: list[Client] = []
        self._by_sock: dict[socket.socket, Client] = {}
        self._fds: list = []  # what select() waits on; rebuilt when a client comes or goes
        self._busy_fds: list = []
        # id * 2 + extended -> the clients whose filters pass it (filled by Medium.deliver; cleared when
        # clients or filters change)
        self._recipients: dict[int, list[Client]] = {}
        self.errors = Histogram()  # s, delivery time minus model end-of-frame time (fixed size: any run's length)
        self.wall_offset = time.time() - time.monotonic()
        self.started = time.monotonic()
        self.running = True
        self._backlogged = False  # some client has records waiting in its outbox
        self.max_clients = 64  # the listen() backlog
        self.refused_clients = 0  # connections beyond MAX_CLIENTS, closed at once
        # the loop's per-frame work compiled (Medium.serve); False: the same loop in Python (tests)
        self.compiled_loop = True

    # -- life cycle -----------------------------------------------------------------------------
    def open(self) -> None:
        # The serving lock (flock on SOCKET.lock, held until this process ends) makes "is a bus
        # here? then take the path" one step: of two buses started at the same moment on one channel
        # the second is refused, instead of unlinking the first one's socket and serving its own.
        self._serving = os.open(f"{self.path}.lock", os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
        try:
            fcntl.flock(self._serving, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self._serving)
            raise RuntimeError(f"a bus is already running on {self.path} (its {self.path}.lock is held)") from None
        if bus_running(str(self.path)):
            os.close(self._serving)
            raise RuntimeError(f"a bus is already running on {self.path}")
        if self.path.exists():
            self.path.unlink()  # stale socket of a bus that died
        self.listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.listener.bind(str(self.path))
        self.listener.listen(self.max_clients)
        self.listener.setblocking(False)
        self._clients_changed()

    def close(self) -> None:
        for client in self.readers:
            client.sock.close()
        self.clients.clear()
        self.readers.clear()
        try:
            self.listener.close()
            self.path.unlink()
        except (OSError, AttributeError):
            pass
        if getattr(self, "_serving", None) is not None:
            os.close(self._serving)  # the lock file stays: removing it would let a third bus lock a new one
            self._serving = None

    def stop(self, *_args) -> None:
        self.running = False

    # -- event loop ----------------------------------------------------------------------------
    def serve(self, duration: float | None = None) -> None:
        deadline = math.inf if duration is None else time.monotonic() + duration
        while self.running:
            now = time.monotonic()
            if now >= deadline:
                break
            if self.bridge is None and self.compiled_loop:
                self._serve_compiled(deadline)
                continue
            # the loop in Python: with a bridge (the compiled loop does not read python-can buses)
            end = self.medium.next_event()
            wake_at = end - self.wake_advance.value
            if self.medium.current is None and self.medium.queued:  # timed frames wait for their time
                wake_at = self.medium.next_ready()
            timeout = min(wake_at, deadline) - now
            # While a frame is on the wire, nothing a client sends can change it, and what they send
            # carries its send time: the clients' sockets are read when it ends, one wake-up instead
            # of one more per frame that arrives meanwhile (a third of them at 1200 msg/s).
            on_wire = self.medium.current is not None
            # select() sleeps with microsecond resolution; epoll's timeout is rounded up to milliseconds
            backlog = [c.sock for c in self.clients if c.outbox] if self._backlogged else []
            readable, writable, _ = select.select(self._busy_fds if on_wire else self._fds, backlog, [],
                                                  max(0.0, min(timeout, 0.2)))
            now = time.monotonic()
            if on_wire and not readable and not writable and wake_at <= deadline and timeout <= 0.2:
                # the wake-up for the frame's end (set wake_advance before it): if early, wait for it
                woke = now
                now = self.wake_advance.wait_out(woke, wake_at, timeout > 0, end, time.monotonic)
                self.end_wait += now - woke
            self._deliver(now)  # first the frame that has ended: its delivery time is the timing error
            if on_wire and self.medium.current is None:  # it has ended: what came meanwhile
                readable = select.select(self._fds, [], [], 0)[0]
            for sock in writable:
                client = self._by_sock.get(sock)
                if client is not None:
                    self._flush(client)
            for sock in readable:
                if sock is self.listener:
                    self._accept()
                elif sock is self.bridge:
                    self._read_bridge(now)
                elif (client := self._by_sock.get(sock)) is not None:  # not dropped in this round
                    self._read(client, now)
            self._advance(time.monotonic())

    def _serve_compiled(self, deadline: float) -> None:
        """The loop below, compiled (Medium.serve, hil/core/_cmedium.c), until something needs Python:
        a client to accept or drop, control records; at most COMPILED_SLICE s at a time."""
        events, busy, frames, end_wait, backlog = self.medium.serve(
            self, deadline, self.listener.fileno(), self.clients, self.readers, self._recipients, OUTBOX_LIMIT, TX_QUEUE,
            self.arrival_window, self.wake_advance, self.errors, self.wall_offset, COMPILED_SLICE)
        self.window_busy += busy
        self.window_frames += frames
        self.end_wait += end_wait
        error = None
        for kind, client, data in events:
            if kind == "error":  # (last: raised once the rest is handled)
                error = data
            elif kind == "accept":
                self._accept()
            elif self._by_sock.get(client.sock) is not client:
                continue  # dropped already
            elif kind == "gone":
                self._drop(client)
            elif kind == "deaf":
                self._deafen(client)
            else:  # "control"
                for record in data:
                    self._control(client, record)
        self._watch()  # (the compiled loop holds and releases clients' transmit queues)
        self._backlogged = backlog or any(c.outbox for c in self.clients)
        if error is not None:
            raise error

    def _advance(self, now: float) -> None:
        """Deliver what has ended by `now` and start the next arbitration winners (back to back)."""
        while True:
            self._deliver(now)
            if not self.medium.try_start(now, back_to_back=True):
                return
            start, end = self.medium.current[0], self.medium.current[1]
            if self.window is not None and self.window[0] <= start < self.window[1]:
                self.window_busy += end - start
                self.window_frames += not self.medium.failing  # frames carried, not failed attempts
            if self.medium.next_event() > now:
                return

    def _deliver(self, now: float) -> None:
        """The frame on the wire, if it has ended by `now`, to every client whose filters pass it (the
        compiled medium writes its record to their sockets, or their outboxes)."""
        delivered = self.medium.deliver(now, self.wall_offset, self._recipients, self.clients, OUTBOX_LIMIT)
        if delivered is None:
            return
        sender, end, record, backlog, gone = delivered
        self.errors.append(now - end)
        if backlog:
            self._backlogged = True
        if gone is not None:
            for client in gone:
                if self._by_sock.get(client.sock) is client:
                    self._deafen(client)
        if self.bridge is not None and sender is not self.bridge:
            self._send_bridge(unpack(record)[0])
        if isinstance(sender, Client) and sender.held and self._by_sock.get(sender.sock) is sender:
            sender.last_arrival = max(sender.last_arrival, end)  # its queue had room from the frame's end
            self._take(sender, now)

    def _accept(self) -> None:
        sock, _ = self.listener.accept()
        if len(self.clients) >= MAX_CLIENTS:  # the compiled loop watches at most this many sockets
            sock.close()  # (the client's can.Bus fails at once: the bus closed before greeting it)
            self.refused_clients += 1
            return
        sock.setblocking(False)
        client = Client(sock)
        self.clients.append(client)
        self.readers.append(client)
        self._by_sock[sock] = client
        self._clients_changed()
        self._send(client, bus_info(self.medium.bitrate))  # before any frame: the client checks its bitrate

    def _clients_changed(self) -> None:
        self._watch()
        self._busy_fds = [self.bridge] if self.bridge is not None else []  # watched while a frame is on the wire
        self._recipients.clear()

    def _watch(self) -> None:
        """What select() waits on when the wire is idle: the listener, every client whose transmit
        queue has room, the bridge."""
        self._fds = ([self.listener, *(sock for sock, c in self._by_sock.items() if not c.held)]
                     + ([self.bridge] if self.bridge is not None else []))

    def _drop(self, client: Client) -> None:
        self.dropped_by_gone_clients += client.dropped
        client.ring = None  # (its memory and eventfd go)
        self.medium.forget(client)  # its error counter, once its last frame is carried
        self._by_sock.pop(client.sock, None)
        client.sock.close()
        if client in self.clients:
            self.clients.remove(client)
        if client in self.readers:
            self.readers.remove(client)
        self._clients_changed()

    def _deafen(self, client: Client) -> None:
        """Its socket failed for writing (it went away): nothing more goes to it, but what it sent
        before it went is still read and carried, until its socket ends (then it is dropped)."""
        if client in self.clients:
            self.clients.remove(client)
            self.dropped_by_gone_clients += client.dropped + len(client.outbox) // RECORD_SIZE
            client.dropped = 0
            client.outbox.clear()
            self._backlogged = any(c.outbox for c in self.clients)
            self._recipients.clear()

    def _read(self, client: Client, now: float) -> None:
        try:
            # no more than its transmit queue has room for: the rest stays in its socket (TX_QUEUE)
            chunk = client.sock.recv(RECORD_SIZE * max(1, TX_QUEUE - self.medium.queued_of(client)))
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            chunk = b""
        if not chunk:
            self._drop(client)
            return
        client.buffer = client.buffer + chunk if client.buffer else chunk
        self._take(client, now)

    def _take(self, client: Client, now: float) -> None:
        """Frames from what `client` sent into the medium, as many as its transmit queue has room for;
        the rest stays in its buffer, and its socket is not read while the queue is full."""
        room = TX_QUEUE - self.medium.queued_of(client)
        data = client.buffer
        # frames arrive when the client sent them (their stamps, CLOCK_MONOTONIC as `now`) if recent
        # enough, else now; a stamp too old is replaced by `now`, and the frames after it must not
        # arrive before it, or the bus would reorder the frames of one sender (hil/core/_cmedium.c)
        used, client.last_arrival, controls, taken = self.medium.read_records(
            data, client, now, now - self.arrival_window, client.last_arrival, max(room, 0))
        client.buffer = data[used:]
        if controls is not None:
            for record in controls:
                self._control(client, record)
        held = taken >= room
        if held != client.held:
            client.held = held
            self._watch()

    def _read_bridge(self, now: float) -> None:
        try:
            self._read_bridge_frames(now)
        except can.CanError as exc:  # the bridged bus went away: keep the emulated bus running
            self.bridge_error = str(exc)
            self.bridge = None
            self._clients_changed()

    def _read_bridge_frames(self, now: float) -> None:
        """Frames other programs sent on the bridged bus enter the medium's arbitration at the time
        they were on that bus (its timestamp, where plausible), as a client's frames do. Not `is_rx`:
        on SocketCAN every frame another process of this host sends comes marked not is_rx; the
        bridge's own frames do not come back there (no receive_own_messages), and on an interface
        that loops them back (udp_multicast) the matcher knows them."""
        earliest = now - self.arrival_window
        while (msg := self.bridge.recv(0)) is not None:
            if msg.is_error_frame or msg.is_fd or self._bridge_loopbacks.is_loopback(msg, now):
                continue  # not a frame, or one this bus mirrored there coming back
            self.bridged_in += 1
            sent = (msg.timestamp or 0.0) - self.wall_offset  # python-can stamps on the wall clock
            self.medium.submit(sent if earliest <= sent <= now else now, can.Message(arbitration_id=msg.arbitration_id, data=msg.data,
                                                is_extended_id=msg.is_extended_id, is_remote_frame=msg.is_remote_frame,
                                                dlc=msg.dlc, channel=self.channel), self.bridge)

    def _send_bridge(self, frame) -> None:
        try:
            out = can.Message(arbitration_id=frame.arbitration_id, data=frame.data, dlc=frame.dlc,
                              is_extended_id=frame.is_extended_id, is_remote_frame=frame.is_remote_frame)
            self.bridge.send(out)
            self._bridge_loopbacks.sent(out, time.monotonic())
            self.bridged_out += 1
        except can.CanError:
            pass

    def _control(self, client: Client, record: bytes) -> None:
        op, flags, ident, data = unpack_control(record)
        self._recipients.clear()
        if op == OP_CLEAR_FILTERS:
            client.filters = []
        elif op == OP_ADD_FILTER:
            can_id, mask = FILTER.unpack(data)
            client.filters.append((can_id, mask, bool(ident & 1), bool(flags & FLAG_EXTENDED)))
        elif op == OP_ECHO:
            client.echo = bool(data[0])
        elif op == OP_RING:
            self._give_ring(client)

    def _give_ring(self, client: Client) -> None:
        """Deliver to `client` through a ring from now on (hil.live.wire, OP_RING): its answer, with
        the ring's memfd and eventfd, goes on the socket behind every record sent there before. With
        records in its outbox, a socket that takes nothing now, or no memory for a ring, it stays on
        its socket (answer: capacity 0, queued behind them)."""
        if client.ring is not None:
            return
        if not client.outbox:
            try:
                memfd, ring = _new_ring()
            except OSError:
                memfd, ring = -1, None
            if ring is not None:
                answer = control(OP_RING, RING.pack(ring.capacity))
                try:
                    sent = socket.send_fds(client.sock, [answer], [memfd, ring.eventfd], socket.MSG_DONTWAIT)
                except (BlockingIOError, InterruptedError):
                    sent = 0
                except OSError:  # gone: its socket's end is read next
                    return
                finally:
                    os.close(memfd)  # (the ring keeps its mapping; the client has its own descriptors)
                if sent:
                    client.ring = ring
                    if sent < len(answer):  # the rest of the answer goes first, the records to the ring
                        client.outbox += answer[sent:]
                        self._backlogged = True
                    return
        self._send(client, control(OP_RING, RING.pack(0)))

    def _send(self, client: Client, record: bytes) -> None:
        """Send a record, or queue it behind those the client's socket could not take yet.

        A Unix socket's buffer holds only a few hundred small records, so a client that is busy for a
        moment would lose frames; they wait here instead, up to OUTBOX_LIMIT (then they are dropped
        and counted, as by a full receive FIFO)."""
        if client.outbox:
            if len(client.outbox) >= OUTBOX_LIMIT:
                client.dropped += 1
            else:
                client.outbox += record
                self._backlogged = True
            return
        try:
            sent = client.sock.send(record)
        except (BlockingIOError, InterruptedError):
            sent = 0
        except OSError:
            self._deafen(client)
            return
        if sent < len(record):
            client.outbox += record[sent:]
            self._backlogged = True

    def _flush(self, client: Client) -> None:
        try:
            sent = client.sock.send(client.outbox)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._deafen(client)
            return
        del client.outbox[:sent]
        self._backlogged = any(c.outbox for c in self.clients)

    # -- statistics ----------------------------------------------------------------------------
    def stats(self) -> dict:
        st = self.medium.stats
        elapsed = max(time.monotonic() - self.started, 1e-9)
        return {"channel": self.channel, "bitrate": self.medium.bitrate, "frames": st.frames, "bits": st.bits,
                "busy_time_s": st.busy_time, "elapsed_s": elapsed, "bus_load": st.busy_time / elapsed,
                "per_id": hex_counts(st.per_id),
                "max_wait_s": st.max_wait, "bridged_in": self.bridged_in, "bridged_out": self.bridged_out,
                "dropped_deliveries": self.dropped_by_gone_clients + sum(c.dropped for c in self.readers),
                "bridge_error": self.bridge_error, "wake_advance_us": self.wake_advance.value * 1e6,
                "end_wait_s": self.end_wait, "timed_late": self.medium.timed_late,
                **({"injected_faults": {"rules": [r.spec for r in self.medium.faults.rules], **st.faults_summary()}}
                   if self.medium.faults is not None else {}),
                **({"window_s": self.window[1] - self.window[0], "window_frames": self.window_frames,
                    "window_bus_load": self.window_busy / (self.window[1] - self.window[0])} if self.window else {}),
                "timing_error_us": self.errors.summary_us()}


def _new_ring() -> tuple[int, Ring]:
    """A delivery ring of RING_RECORDS records and its memfd (the caller closes it once sent)."""
    memfd = os.memfd_create("canarm-hil-ring", os.MFD_CLOEXEC | os.MFD_ALLOW_SEALING)  # (Ring seals its size)
    try:
        efd = os.eventfd(0, os.EFD_CLOEXEC | os.EFD_NONBLOCK)
        try:
            return memfd, Ring(memfd, efd, RING_RECORDS)
        except BaseException:
            os.close(efd)
            raise
    except BaseException:
        os.close(memfd)
        raise


def run_bus(channel: str, bitrate: float, duration: float | None = None, stats_path: Path | None = None,
            report_every: float = 0.0, window: tuple[float, float] | None = None, bridge: str | None = None,
            echo=print, priority: str = "realtime", start: StartSignal | None = None,
            poll_idle: bool = False, faults: list[str] = (), seed: int = 0) -> dict:
    """Run a bus process until SIGINT/SIGTERM or `duration`; write its statistics to `stats_path`.

    `bridge` is "INTERFACE:CHANNEL" of a python-can bus to mirror, e.g. "socketcan:vcan0". With
    `start` (hil up's start signal), the statistics window is the task's, once it is sent. `faults`:
    rules to inject (hil.core.faults), their draws seeded by `seed` and the channel; their time windows
    count from task time 0 (with `start`, once it is sent) or else from now."""
    # a bad rule fails here, before anything opens
    injector = bus_faults(list(faults), seed, channel, None if start is not None else time.monotonic())
    tighten_timer_slack()
    got = raise_priority("bus", priority, poll_idle)
    bridge_bus = open_bridge(bridge, bitrate) if bridge else None
    server = BusServer(channel, bitrate, window=window, bridge=bridge_bus, faults=injector)
    server.open()
    signal.signal(signal.SIGTERM, server.stop)
    signal.signal(signal.SIGINT, server.stop)
    echo(f"bus {channel!r} at {bitrate:g} bit/s on {server.path}; {got}")
    if injector is not None:
        echo(f"bus {channel}: injecting faults: {', '.join(r.spec for r in injector.rules)} (seed {seed})")
    if start is not None:  # the bus serves while the others set up: the window comes in a thread
        threading.Thread(target=_window_from, args=(start, server, echo), daemon=True).start()
    freeze_heap()
    try:
        if report_every > 0:
            end = math.inf if duration is None else time.monotonic() + duration
            while server.running and time.monotonic() < end:
                server.serve(min(report_every, end - time.monotonic()))
                st = server.stats()
                echo(f"bus {channel}: {st['frames']} frames, load {st['bus_load']:.1%}")
        else:
            server.serve(duration)
    finally:
        stats = server.stats()
        server.close()
        if bridge_bus is not None:
            bridge_bus.shutdown()
        if stats_path is not None:
            Path(stats_path).write_text(json.dumps(stats, indent=2) + "\n")
    return stats


def _window_from(start: StartSignal, server: BusServer, echo) -> None:
    try:
        epoch, duration = start.wait()
    except StartError as exc:
        echo(f"bus {server.channel}: {exc}")
        return
    server.window = (epoch, epoch + duration)
    if server.medium.faults is not None:
        server.medium.faults.task_zero = epoch  # the rules' time windows count from here


def socketcan_status(channel: str = "vcan0") -> tuple[bool, str]:
    """Whether SocketCAN is usable here (AF_CAN in the kernel, the interface up), and why not."""
    if not hasattr(socket, "AF_CAN"):
        return False, "this Python has no AF_CAN (SocketCAN) support"
    try:
        sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return False, f"this kernel has no SocketCAN (AF_CAN: {exc.strerror}); SocketCAN tests skipped"
    try:
        sock.bind((channel,))
    except OSError as exc:
        return False, (f"no {channel} ({exc.strerror}); create it with: sudo modprobe vcan && "
                       f"sudo ip link add dev {channel} type vcan && sudo ip link set {channel} up")
    finally:
        sock.close()
    return True, ""
