"""A simulated Crazyflie that speaks CRTP over UDP: the peer of cflib's `udp://` link.

With it a rehearsal runs the real cflib stack end to end — its connection set-up (link
service, protocol version, log and parameter tables of contents, memory count, parameter
values), parameter writes, a log block streaming telemetry, arming, the extpos stream, velocity
setpoints, notify-setpoint-stop, the high-level takeoff, land and stop, emergency stop and
its watchdog — against the fast simulator (`links.SimSwarm`), which applies the firmware's rules to
what arrives. Each datagram is one CRTP packet: the header byte (port << 4 | 3 << 2 | channel)
and up to 30 bytes of payload, as cflib's UDP driver sends it.

What is simulated and what is not: the packet formats are the ones cflib 0.1.34 writes and
parses (protocol version 12, tables of contents v2); the peer answers as the firmware does to
what cflib asks during connection and flight, and nothing else (no console, no memories, no
trajectory upload). Every packet the peer receives is recorded with its arrival time, so tests
check rates and order where the drone would see them. A lost link (`SimSwarm.link_lost`) drops
everything in both directions.
"""

from __future__ import annotations

import socket
import struct
import threading
import time
import zlib

PROTOCOL_VERSION = 12
PARAM, COMMANDER, MEM, LOGGING, LOCALIZATION, GENERIC, HL, SUPERVISOR, PLATFORM, LINKCTRL = (
    2, 3, 4, 5, 6, 7, 8, 9, 13, 15)

# The variables this Crazyflie shows: (group, name, cflib type code)
LOG_FLOAT, LOG_UINT16 = 0x07, 0x02
LOG_VARIABLES = (*(("stateEstimate", n, LOG_FLOAT) for n in ("x", "y", "z", "vx", "vy", "vz")),
                 ("pm", "vbat", LOG_FLOAT), ("supervisor", "info", LOG_UINT16))
LOG_PACK = {LOG_FLOAT: "<f", LOG_UINT16: "<H", 0x01: "<B", 0x03: "<L", 0x04: "<b", 0x05: "<h", 0x06: "<i"}
PARAM_UINT8, PARAM_FLOAT = 0x08, 0x06
PARAMS = (("stabilizer", "estimator", PARAM_UINT8, 1), ("kalman", "resetEstimation", PARAM_UINT8, 0),
          ("commander", "enHighLevel", PARAM_UINT8, 1), ("supervisor", "tmblChckEn", PARAM_UINT8, 1))
PARAM_PACK = {PARAM_UINT8: "<B", PARAM_FLOAT: "<f"}


def _toc_crc(entries) -> int:
    return zlib.crc32(repr(entries).encode()) & 0xFFFFFFFF


def header(port: int, channel: int) -> int:
    return (port & 0x0F) << 4 | 3 << 2 | (channel & 0x03)


class CrtpPeer:
    """Drone `index` of `swarm`, answering CRTP on 127.0.0.1:`port` (0: any free port)."""

    def __init__(self, swarm, index: int, port: int = 0, host: str = "127.0.0.1"):
        self.swarm, self.i = swarm, index
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, port))
        self.sock.settimeout(0.002)
        self.uri = f"udp://{host}:{self.sock.getsockname()[1]}"
        self.client = None  # where replies go: whoever spoke last
        self.params = {(g, n): v for g, n, _, v in PARAMS}
        self.blocks: dict[int, dict] = {}  # log block id -> {"vars": [(toc id, fetch type)], "period": s, "next": t}
        self.received: list[tuple[float, str]] = []  # what arrived, decoded, with its time
        self.estimator_resets = 0
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name=f"crtp-peer-{index}", daemon=True)
        self.t0 = time.monotonic()

    def start(self):
        self.thread.start()
        return self

    def close(self):
        self._stop.set()
        if self.thread.is_alive():
            self.thread.join(timeout=2)
        self.sock.close()

    def names(self) -> list[str]:
        return [n for _, n in self.received]

    # -- the wire -------------------------------------------------------------------------------
    def _send(self, port: int, channel: int, data: bytes):
        if self.client is not None and not self.swarm.link_lost[self.i]:
            self.sock.sendto(bytes([header(port, channel)]) + bytes(data), self.client)

    def _run(self):
        while not self._stop.is_set():
            try:
                packet, addr = self.sock.recvfrom(64)
            except socket.timeout:
                packet = None
            except OSError:
                return
            if packet and not self.swarm.link_lost[self.i]:
                self.client = addr
                self._handle(packet[0] >> 4 & 0x0F, packet[0] & 0x03, packet[1:])
            self._stream_logs(time.monotonic())

    def _note(self, name: str):
        self.received.append((time.monotonic(), name))

    def _handle(self, port: int, ch: int, d: bytes):
        sw, i = self.swarm, self.i
        if port == LINKCTRL and ch == 1:  # link service "source": who are you?
            self._send(LINKCTRL, 1, b"Bitcraze Crazyflie")
        elif port == PLATFORM and ch == 1 and d[:1] == b"\x00":  # protocol version
            self._send(PLATFORM, 1, bytes([0, PROTOCOL_VERSION]))
        elif port == MEM and ch == 0 and d[:1] == b"\x01":  # number of memories: none
            self._send(MEM, 0, bytes([1, 0]))
        elif port in (LOGGING, PARAM) and ch == 0:
            self._toc(port, d)
        elif port == LOGGING and ch == 1:
            self._log_settings(d)
        elif port == PARAM and ch in (1, 2):
            self._param(ch, d)
        elif port == LOCALIZATION and ch == 0 and len(d) >= 12:
            self._note("extpos")
        elif port == GENERIC and ch == 0 and d[:1] == bytes([8]) and len(d) >= 17:  # velocity world
            vx, vy, vz, _ = struct.unpack("<ffff", d[1:17])
            self._note("velocity")
            sw.velocity(i, (vx, vy, vz))
        elif port == GENERIC and ch == 1 and d[:1] == b"\x00":  # meta: notify setpoint stop
            self._note("notify_setpoint_stop")
            sw.notify_stop(i)
        elif port == COMMANDER:  # the legacy roll/pitch/yaw/thrust setpoint (cflib sends 0 at close)
            self._note("setpoint_rpyt")
        elif port == HL and d[:1] in (b"\x07", b"\x08") and len(d) >= 15:  # takeoff / land, v2
            _, _, height, _, _, duration = struct.unpack("<BBff?f", d[:15])
            if d[0] == 7:
                self._note("takeoff")
                sw.takeoff(i, height, duration)
            else:
                self._note("land")
                sw.land(i, height, duration)
        elif port == HL and d[:1] == b"\x03":  # stop: motors off
            self._note("stop_motors")
            sw.stop_motors(i)
        elif port == SUPERVISOR and ch == 1 and d:
            self._supervisor(d)
        elif port == SUPERVISOR and ch == 0 and d[:1] == b"\x0c":
            self._send(SUPERVISOR, 0, bytes([0x8C]) + struct.pack("<H", self._state_bits()))

    # -- tables of contents, parameters, logging ------------------------------------------------
    def _entries(self, port: int):
        if port == LOGGING:
            return [(t, g, n) for g, n, t in LOG_VARIABLES]
        return [(t, g, n) for g, n, t, _ in PARAMS]

    def _toc(self, port: int, d: bytes):
        entries = self._entries(port)
        if d[:1] == b"\x03":  # info v2: count and CRC
            self._send(port, 0, bytes([3]) + struct.pack("<HI", len(entries), _toc_crc(entries)) + bytes([16, 128]))
        elif d[:1] == b"\x02" and len(d) >= 3:  # item v2
            ident = struct.unpack("<H", d[1:3])[0]
            if ident < len(entries):
                t, g, n = entries[ident]
                self._send(port, 0, bytes([2]) + d[1:3] + bytes([t]) + g.encode() + b"\0" + n.encode() + b"\0")

    def _param(self, ch: int, d: bytes):
        ident = struct.unpack("<H", d[:2])[0]
        if ident >= len(PARAMS):
            return
        g, n, t, _ = PARAMS[ident]
        fmt = PARAM_PACK[t]
        if ch == 2:  # write: take it, answer with the value now held
            value = struct.unpack(fmt, d[2:2 + struct.calcsize(fmt)])[0]
            self.params[(g, n)] = value
            self._note(f"param {g}.{n}={value}")
            if (g, n) == ("kalman", "resetEstimation") and value:
                self.estimator_resets += 1
            self._send(PARAM, 2, d[:2] + struct.pack(fmt, self.params[(g, n)]))
        else:  # read: id, status 0, value
            self._send(PARAM, 1, d[:2] + b"\x00" + struct.pack(fmt, self.params[(g, n)]))

    def _log_settings(self, d: bytes):
        cmd = d[0]
        if cmd == 5:  # reset: every block gone
            self.blocks.clear()
            self._send(LOGGING, 1, bytes([5, 0, 0]))
        elif cmd in (6, 7) and len(d) >= 2:  # create / append block v2: (type byte, id lo, id hi)*
            block = d[1]
            items = [(struct.unpack("<H", d[k + 1:k + 3])[0], d[k] & 0x0F) for k in range(2, len(d) - 2, 3)]
            if cmd == 6 and block in self.blocks:
                self._send(LOGGING, 1, bytes([cmd, block, 17]))  # EEXIST
                return
            entry = self.blocks.setdefault(block, {"vars": [], "period": None, "next": 0.0})
            entry["vars"].extend(items)
            self._send(LOGGING, 1, bytes([cmd, block, 0]))
        elif cmd == 3 and len(d) >= 3:  # start, period in 10 ms
            if d[1] in self.blocks:
                self.blocks[d[1]]["period"] = d[2] / 100.0
                self.blocks[d[1]]["next"] = time.monotonic()
                self._note("log start")
            self._send(LOGGING, 1, bytes([3, d[1], 0 if d[1] in self.blocks else 2]))
        elif cmd in (2, 4) and len(d) >= 2:  # delete / stop
            if cmd == 2:
                self.blocks.pop(d[1], None)
            elif d[1] in self.blocks:
                self.blocks[d[1]]["period"] = None
            self._send(LOGGING, 1, bytes([cmd, d[1], 0]))

    def _value(self, ident: int) -> float:
        sw, i = self.swarm, self.i
        g, n, _ = LOG_VARIABLES[ident]
        with sw.lock:
            if g == "stateEstimate" and n.startswith("v"):
                return float(sw.vel[i]["xyz".index(n[1])])
            if g == "stateEstimate":
                return float((sw.pos[i] + sw.estimate_offset[i])["xyz".index(n)])
            if g == "pm":
                return float(sw.battery[i])
        return self._state_bits()

    def _stream_logs(self, now: float):
        for block, entry in self.blocks.items():
            if entry["period"] and now >= entry["next"]:
                entry["next"] += entry["period"]
                stamp = int((now - self.t0) * 1000) & 0xFFFFFF
                data = bytes([block]) + struct.pack("<I", stamp)[:3]
                for ident, fetch in entry["vars"]:
                    value = self._value(ident)
                    data += struct.pack(LOG_PACK[fetch], int(value) if fetch != LOG_FLOAT else value)
                self._send(LOGGING, 2, data)

    # -- supervisor -----------------------------------------------------------------------------
    def _state_bits(self) -> int:
        sw, i = self.swarm, self.i
        with sw.lock:
            mode, armed = sw.mode[i], bool(sw.armed[i])
        bits = 1 << 0 | (armed << 1) | (armed << 3)  # can be armed; armed; can fly
        if mode in ("takeoff", "velocity", "hover_hl", "land"):
            bits |= 1 << 4
        if mode == "stopped":
            bits |= 1 << 6  # locked: an emergency stop latches until reboot
        return bits

    def _supervisor(self, d: bytes):
        cmd = d[0]
        if cmd == 1 and len(d) >= 2:  # arming request
            self._note("arm" if d[1] else "disarm")
            if d[1]:
                self.swarm.arm(self.i)
            self._send(SUPERVISOR, 1, bytes([0x81, 1, int(bool(self.swarm.armed[self.i]))]))
        elif cmd == 3:
            self._note("emergency_stop")
            self.swarm.emergency_stop(self.i)
        elif cmd == 4:
            self._note("watchdog")
            self.swarm.watchdog(self.i)


def peers_for(swarm) -> list[CrtpPeer]:
    """One started peer per drone of `swarm`, each on its own free local port."""
    return [CrtpPeer(swarm, i).start() for i in range(swarm.n)]

