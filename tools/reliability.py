#!/usr/bin/env python3
"""The server under hostile and careless clients and a busy machine: a
bounded load-and-fault run that starts its own server, stops by itself
(about six minutes) and prints what it measured, as JSON and as the tables
of docs/reliability.md.

    cargo build --release
    python3 tools/reliability.py [--server target/release/formation-server] [--out results.json]

Phases, each against a fresh server on an ephemeral port of this machine:

  idle flood      as many idle TCP connections as the file limit allows,
                  from 40 loopback addresses; a normal client keeps asking
  slowloris       500 clients sending their headers a byte a second
  stalled readers 50 WebSocket viewers that never read, next to one that does
  command flood   one WebSocket client sending commands as fast as it can
  session flood   POST /v1/sessions as fast as possible, from one address
                  and from fifty
  hogs            50 recorded sessions with two CPU hogs for 30 s: no
                  recording fails, every gap is marked, `replay --fill`
                  restores every state; then kill -9 (with the hogs still on)
                  and a restart that recovers the files: how much was lost
  hogs, idle      the same with the writers at SCHED_IDLE (--recorder-priority
                  idle), which the hogs starve, ended by SIGTERM once the
                  hogs stop: the files have gaps, marked, and filling
                  restores every state
  SIGTERM         50 recorded sessions, two hogs and 20 stalled viewers:
                  how long the server takes to exit, and what it leaves

Only the Python standard library; Linux (it reads /proc and binds
127.0.x.y source addresses).
"""

import argparse
import base64
import http.client
import json
import os
import platform
import re
import resource
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# ---------------------------------------------------------------- helpers


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def call(port, method, path, body=None, src=None, timeout=10):
    """One HTTP request; returns (status, decoded JSON or text)."""
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout, source_address=(src, 0) if src else None)
    try:
        headers = {"content-type": "application/json"} if body is not None else {}
        c.request(method, path, body=json.dumps(body) if body is not None else None, headers=headers)
        r = c.getresponse()
        data = r.read()
        try:
            return r.status, json.loads(data)
        except ValueError:
            return r.status, data.decode("utf-8", "replace")
    finally:
        c.close()


def percentile(xs, p):
    if not xs:
        return None
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(p / 100 * (len(xs) - 1))))]


def ms(x):
    return None if x is None else round(x * 1e3, 2)


# Every folder made for a server, removed at the end unless --keep.
FOLDERS = []


class Server:
    """formation-server on an ephemeral loopback port, with its own recordings folder."""

    def __init__(self, binary, extra=(), folder=None):
        self.binary = binary
        if folder is None:
            folder = tempfile.mkdtemp(prefix="formation-reliability-")
            FOLDERS.append(folder)
        self.folder = folder
        self.port = free_port()
        self.log = open(os.path.join(self.folder, "server.log"), "ab")
        args = [binary, "--listen", f"127.0.0.1:{self.port}", "--no-demo", "true", "--recordings-dir", self.folder, *extra]
        self.proc = subprocess.Popen(args, stdout=self.log, stderr=self.log)
        deadline = time.time() + 20
        while time.time() < deadline:
            try:
                if call(self.port, "GET", "/healthz", timeout=1)[0] == 200:
                    return
            except OSError:
                pass
            time.sleep(0.05)
        raise RuntimeError(f"the server did not start; see {self.folder}/server.log")

    def rss_mb(self):
        try:
            with open(f"/proc/{self.proc.pid}/status") as f:
                for line in f:
                    if line.startswith("VmRSS:"):
                        return round(int(line.split()[1]) / 1024, 1)
        except OSError:
            return None

    def cpu_seconds(self):
        with open(f"/proc/{self.proc.pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def metric(self, name):
        _, text = call(self.port, "GET", "/metrics")
        total = 0.0
        for line in text.splitlines():
            if line.startswith(name) and (line[len(name)] in " {"):
                total += float(line.rsplit(" ", 1)[1])
        return total

    def stop(self, sig=signal.SIGTERM, timeout=60):
        """Sends `sig`; returns the seconds until the process ended."""
        t = time.time()
        self.proc.send_signal(sig)
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            return None
        return time.time() - t


class WebSocket:
    """A minimal RFC 6455 client: enough to stream, send commands, and stall."""

    def __init__(self, port, path, src="127.0.0.1", rcvbuf=None, timeout=5):
        s = socket.socket()
        if rcvbuf:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        s.bind((src, 0))
        s.settimeout(timeout)
        s.connect(("127.0.0.1", port))
        key = base64.b64encode(os.urandom(16)).decode()
        s.sendall(
            (
                f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
            ).encode()
        )
        buf = b""
        while b"\r\n\r\n" not in buf:
            chunk = s.recv(4096)
            if not chunk:
                raise ConnectionError("closed during the handshake")
            buf += chunk
        head, self.buf = buf.split(b"\r\n\r\n", 1)
        status = head.split(b"\r\n", 1)[0]
        if b" 101 " not in status:
            raise ConnectionError(status.decode())
        self.sock = s
        self.lock = threading.Lock()

    def _frame(self, opcode, payload):
        mask = os.urandom(4)
        n = len(payload)
        if n < 126:
            head = struct.pack("!BB", 0x80 | opcode, 0x80 | n)
        elif n < 65536:
            head = struct.pack("!BBH", 0x80 | opcode, 0x80 | 126, n)
        else:
            head = struct.pack("!BBQ", 0x80 | opcode, 0x80 | 127, n)
        masked = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
        with self.lock:
            self.sock.sendall(head + mask + masked)

    def send(self, obj):
        self._frame(1, json.dumps(obj).encode())

    def _need(self, n):
        while len(self.buf) < n:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("closed")
            self.buf += chunk

    def recv(self):
        """The next data frame as (opcode, payload); answers pings."""
        while True:
            self._need(2)
            b0, b1 = self.buf[0], self.buf[1]
            n, at = b1 & 0x7F, 2
            if n == 126:
                self._need(4)
                n, at = struct.unpack("!H", self.buf[2:4])[0], 4
            elif n == 127:
                self._need(10)
                n, at = struct.unpack("!Q", self.buf[2:10])[0], 10
            self._need(at + n)
            payload, self.buf = self.buf[at : at + n], self.buf[at + n :]
            opcode = b0 & 0x0F
            if opcode == 9:
                self._frame(10, payload)
                continue
            if opcode == 8:
                raise ConnectionError(f"closed by the server: {struct.unpack('!H', payload[:2])[0] if len(payload) >= 2 else ''}")
            return opcode, payload

    def close(self):
        try:
            self.sock.close()
        except OSError:
            pass


def peer_closed(s):
    """Whether the server has closed this idle socket."""
    try:
        return s.recv(1, socket.MSG_DONTWAIT | socket.MSG_PEEK) == b""
    except BlockingIOError:
        return False
    except OSError:
        return True


def healthz_probe(port, stop, out):
    """A normal client asking /healthz every 100 ms until `stop` is set."""
    while not stop.is_set():
        t = time.time()
        try:
            s, _ = call(port, "GET", "/healthz", timeout=5)
            out.append((s, time.time() - t))
        except OSError as e:
            out.append((str(e), time.time() - t))
        time.sleep(0.1)


def probe_summary(samples):
    ok = [dt for s, dt in samples[:] if s == 200]
    return {"requests": len(samples), "served": len(ok), "p50_ms": ms(percentile(ok, 50)), "max_ms": ms(max(ok) if ok else None)}


def circle_spec(n, rate_hz=50, extra=None):
    """n vehicles on a circle of their places around the leader, each linked to the next."""
    import math

    vehicles, formation = [], []
    for i in range(n):
        a = 2 * math.pi * i / n
        vehicles.append({"x": 12 * math.cos(a) + 3, "y": 12 * math.sin(a) - 2, "theta": 0})
        j = (i + 1) % n
        b = 2 * math.pi * j / n
        formation.append({
            "leader_offset": {"x": 10 * math.cos(a), "y": 10 * math.sin(a)},
            "neighbours": [{"index": j, "offset": {"x": 10 * (math.cos(a) - math.cos(b)), "y": 10 * (math.sin(a) - math.sin(b))}}] if n > 1 else [],
        })
    spec = {"vehicles": vehicles, "formation": {"vehicles": formation}, "rate_hz": rate_hz,
            "leader": {"position": {"x": 0, "y": 0}, "mode": {"mode": "path", "waypoints": [{"x": 0, "y": 0}, {"x": 40, "y": 0}, {"x": 40, "y": 40}], "speed": 1, "looping": True}}}
    spec.update(extra or {})
    return spec


def hogs(n):
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


def stop_hogs(ps):
    for p in ps:
        p.kill()
    for p in ps:
        p.wait()


# ---------------------------------------------------------------- phases


def idle_flood(binary):
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
    target = min(20_000, hard - 300)
    srv = Server(binary)
    stop, samples = threading.Event(), []
    socks, failed_connects = [], 0
    t0 = time.time()
    probe = threading.Thread(target=healthz_probe, args=(srv.port, stop, samples))
    probe.start()
    # 600 from each address: past the per-address cap (512) as well as
    # the total (8,192). Connects are started without waiting, so that the
    # flood arrives within a second or two, well inside the 10 s the
    # server gives a connection to send its headers.
    per_address = 600
    for i in range(target):
        s = socket.socket()
        try:
            s.bind((f"127.0.1.{1 + i // per_address}", 0))
            s.setblocking(False)
            s.connect_ex(("127.0.0.1", srv.port))
            socks.append(s)
        except OSError:
            failed_connects += 1
            s.close()
    opened = time.time() - t0
    time.sleep(3)
    refused = sum(peer_closed(s) for s in socks)
    rss = srv.rss_mb()
    during = probe_summary(samples)
    # The header-read timeout (10 s) closes the idle ones the server kept.
    deadline = time.time() + 20
    while time.time() < deadline and not all(peer_closed(s) for s in socks):
        time.sleep(0.5)
    closed_after = time.time() - t0
    still_open = sum(not peer_closed(s) for s in socks)
    stop.set()
    probe.join()
    for s in socks:
        s.close()
    out = {
        "connections_opened": len(socks),
        "connect_failures": failed_connects,
        "seconds_to_open": round(opened, 1),
        "closed_within_3_s": refused,
        "open_after_3_s": len(socks) - refused,
        "seconds_until_all_closed": round(closed_after, 1),
        "still_open_at_the_end": still_open,
        "normal_client": probe_summary(samples),
        "normal_client_during_flood": during,
        "server_rss_mb_during": rss,
        "metrics_connections_refused": srv.metric("formation_connections_refused_total"),
        "metrics_connections_evicted": srv.metric("formation_connections_evicted_total"),
    }
    srv.stop()
    resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
    return out


def slowloris(binary, n=500):
    srv = Server(binary)
    stop, samples = threading.Event(), []
    probe = threading.Thread(target=healthz_probe, args=(srv.port, stop, samples))
    probe.start()
    socks = []
    t0 = time.time()
    for i in range(n):
        s = socket.socket()
        s.bind((f"127.0.2.{1 + i // 250}", 0))
        s.connect(("127.0.0.1", srv.port))
        s.sendall(f"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1:{srv.port}\r\nX-Slow: ".encode())
        s.setblocking(False)
        socks.append(s)
    closed_at = [None] * n
    while time.time() - t0 < 20 and any(c is None for c in closed_at):
        for i, s in enumerate(socks):
            if closed_at[i] is None:
                try:
                    if peer_closed(s):
                        raise OSError("closed")
                    s.send(b"a")
                except OSError:
                    closed_at[i] = time.time() - t0
        time.sleep(1)
    stop.set()
    probe.join()
    for s in socks:
        s.close()
    closed = [c for c in closed_at if c is not None]
    out = {
        "clients": n,
        "closed_by_the_server": len(closed),
        "closed_after_s": {"first": round(min(closed), 1) if closed else None, "last": round(max(closed), 1) if closed else None},
        "normal_client": probe_summary(samples),
    }
    srv.stop()
    return out


def stalled_readers(binary, n=50):
    srv = Server(binary, ["--max-clients-per-session", "128"])
    s, info = call(srv.port, "POST", "/v1/sessions", circle_spec(200, 50, {"record": False}))
    sid = info["id"]
    path = f"/v1/sessions/{sid}/ws?frame_rate_hz=50&forces=true"
    rss0 = srv.rss_mb()
    stalled = [WebSocket(srv.port, path, src="127.0.4.1", rcvbuf=4096) for _ in range(n)]
    good = WebSocket(srv.port, path)
    frames, t0 = 0, time.time()
    good.sock.settimeout(5)
    rss_peak = rss0
    evicted_at = None
    while time.time() - t0 < 25:
        op, payload = good.recv()
        if payload.startswith(b'{"type":"state"'):
            frames += 1
        if frames % 50 == 0:
            rss_peak = max(rss_peak, srv.rss_mb() or 0)
            _, si = call(srv.port, "GET", f"/v1/sessions/{sid}")
            if evicted_at is None and si["clients"] <= 1:
                evicted_at = time.time() - t0
    _, si = call(srv.port, "GET", f"/v1/sessions/{sid}")
    out = {
        "stalled_viewers": n,
        "frame_bytes_approx": len(payload),
        "all_evicted_after_s": round(evicted_at, 1) if evicted_at else None,
        "clients_left": si["clients"],
        "good_viewer_frames_per_s": round(frames / (time.time() - t0), 1),
        "server_rss_mb": {"before": rss0, "peak": rss_peak},
        "metrics_evicted": srv.metric("formation_ws_closed_stalled_total"),
    }
    for w in stalled:
        w.close()
    good.close()
    srv.stop()
    return out


def command_flood(binary, seconds=5):
    srv = Server(binary)
    _, paced = call(srv.port, "POST", "/v1/sessions", {"preset": "paper-fig6-diamond", "rate_hz": 50, "record": False})
    _, target = call(srv.port, "POST", "/v1/sessions", {"preset": "paper-fig6-diamond", "record": False})
    before = call(srv.port, "GET", f"/v1/sessions/{paced['id']}")[1]
    ws = WebSocket(srv.port, f"/v1/sessions/{target['id']}/ws")
    counts = {"ack": 0, "rate_limited": 0, "other": 0}
    done = threading.Event()

    def reader():
        ws.sock.settimeout(1)
        while not done.is_set():
            try:
                _, p = ws.recv()
            except (socket.timeout, ConnectionError):
                continue
            if p.startswith(b'{"type":"ack"'):
                counts["ack"] += 1
            elif b'"rate_limited"' in p:
                counts["rate_limited"] += 1
            elif b'"type":"error"' in p:
                counts["other"] += 1

    t = threading.Thread(target=reader)
    t.start()
    sent, t0 = 0, time.time()
    cpu0 = srv.cpu_seconds()
    while time.time() - t0 < seconds:
        ws.send({"type": "set_leader", "request_id": sent, "leader": {"mode": "go_to", "target": {"x": sent % 50, "y": 3}}})
        sent += 1
    elapsed = time.time() - t0
    time.sleep(1)
    done.set()
    t.join()
    after = call(srv.port, "GET", f"/v1/sessions/{paced['id']}")[1]
    out = {
        "commands_sent": sent,
        "per_second": round(sent / elapsed),
        "acked": counts["ack"],
        "refused_rate_limited": counts["rate_limited"],
        "other_errors": counts["other"],
        "server_cpu_percent_of_a_core": round(100 * (srv.cpu_seconds() - cpu0) / (elapsed + 1)),
        "paced_session_late_ticks": after["timing"]["late_ticks"] - before["timing"]["late_ticks"],
        "paced_session_ticks": after["tick"] - before["tick"],
    }
    ws.close()
    srv.stop()
    return out


def session_flood(binary, seconds=3):
    srv = Server(binary)
    statuses = {}
    t0 = time.time()
    while time.time() - t0 < seconds:
        s, _ = call(srv.port, "POST", "/v1/sessions", {"preset": "paper-fig6-diamond", "record": False})
        statuses[str(s)] = statuses.get(str(s), 0) + 1
    one = dict(sorted(statuses.items()))
    # Fifty addresses, each as fast as it can, big sessions (paused, so
    # that it is the memory budget that is tested, not the CPU): the budget.
    many, lock = {}, threading.Lock()
    spec = circle_spec(2_000, 10, {"record": False, "paused": True})
    body_codes = {}

    def client(i):
        for _ in range(12):
            try:
                s, b = call(srv.port, "POST", "/v1/sessions", spec, src=f"127.0.5.{1 + i}", timeout=30)
            except OSError as e:
                s, b = str(e), {}
            with lock:
                many[str(s)] = many.get(str(s), 0) + 1
                if isinstance(b, dict) and "code" in b:
                    body_codes[b["code"]] = body_codes.get(b["code"], 0) + 1

    threads = [threading.Thread(target=client, args=(i,)) for i in range(50)]
    t1 = time.time()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    out = {
        "one_address": {"seconds": seconds, "statuses": one},
        "fifty_addresses_2000_vehicles_each_paused": {"seconds": round(time.time() - t1, 1), "statuses": dict(sorted(many.items())), "error_codes": body_codes},
        "sessions_at_the_end": len(call(srv.port, "GET", "/v1/sessions")[1]),
        "server_rss_mb": srv.rss_mb(),
        "healthz_ms": ms(timed_healthz(srv.port)),
    }
    srv.stop()
    return out


def timed_healthz(port):
    t = time.time()
    call(port, "GET", "/healthz")
    return time.time() - t


def recorded_sessions(srv, n):
    ids = []
    for i in range(n):
        # Five clients' worth each: the creation rate is per address.
        s, b = call(srv.port, "POST", "/v1/sessions", {"preset": "paper-fig10-passage", "rate_hz": 50, "record": True, "name": f"hog {i}"}, src=f"127.0.7.{1 + i // 5}")
        if s != 201:
            raise RuntimeError(f"creating session {i}: {s} {b}")
        ids.append(b["id"])
    return ids


def fill_check(binary, path):
    """`replay --fill` on one recording, then `replay` on the result."""
    out = path + ".filled.mcap"
    r = subprocess.run([binary, "replay", path, "--fill", out], capture_output=True, text=True)
    if r.returncode != 0:
        return {"ok": False, "error": (r.stderr or r.stdout).strip()[-300:]}
    m = re.search(r"filled (\d+) gaps with (\d+) states", r.stdout)
    r2 = subprocess.run([binary, "replay", out], capture_output=True, text=True)
    m2 = re.search(r"replayed (\d+) ticks .* compared (\d+) recorded states", r2.stdout)
    os.remove(out)
    ticks, compared = (int(m2.group(1)), int(m2.group(2))) if m2 else (0, 0)
    return {"ok": r2.returncode == 0, "gaps": int(m.group(1)), "filled": int(m.group(2)), "ticks": ticks, "states": compared}


def hog_phase(binary, sessions=50, seconds=30, priority="low", end="kill"):
    """`end`: `kill` (kill -9 with the hogs on, then a restart recovers the
    files) or `term` (the hogs stopped, five seconds for the writers to
    catch up, then SIGTERM: the files are finished, gaps and all)."""
    srv = Server(binary, ["--recorder-priority", priority])
    ids = recorded_sessions(srv, sessions)
    time.sleep(2)
    hs = hogs(2)
    t0 = time.time()
    time.sleep(seconds)
    infos = [call(srv.port, "GET", f"/v1/sessions/{i}")[1] for i in ids]
    dropped = sum(i["recording"]["dropped_states"] for i in infos)
    failed = sum(i["recording"]["state"] == "failed" for i in infos)
    late = sum(i["timing"]["late_ticks"] for i in infos)
    ticks = sum(i["tick"] for i in infos)
    if end == "kill":
        # kill -9 with the hogs still on.
        kill_ns = time.time_ns()
        srv.proc.kill()
        srv.proc.wait()
        stop_hogs(hs)
        # A new server on the folder recovers what the crash left.
        again = Server(binary, folder=srv.folder)
        _, recs = call(again.port, "GET", "/v1/recordings")
        kept = [r for r in recs if r["state"] == "recovered"]
        lost = [(kill_ns - r["end_ns"]) / 1e9 for r in kept if r.get("end_ns")]
        ending = {
            "kill_9": {
                "recordings_recovered": len(kept),
                "lost_seconds": {"mean": round(sum(lost) / len(lost), 2) if lost else None, "max": round(max(lost), 2) if lost else None},
            }
        }
    else:
        stop_hogs(hs)
        time.sleep(5)
        took = srv.stop(signal.SIGTERM)
        again = Server(binary, folder=srv.folder)
        _, recs = call(again.port, "GET", "/v1/recordings")
        kept = [r for r in recs if r["state"] == "finished"]
        ending = {"sigterm_after_the_hogs": {"exit_seconds": round(took, 2) if took else None, "recordings_finished": len(kept)}}
    checks = [fill_check(binary, os.path.join(srv.folder, r["name"])) for r in kept]
    # Every state up to the last one kept: ticks / (50 Hz / 10 Hz recorded).
    complete = sum(c["ok"] and c["states"] == c["ticks"] // 5 for c in checks)
    again.stop()
    return {
        "recorder_priority": priority,
        "sessions": sessions,
        "hog_seconds": seconds,
        "recordings_failed": failed,
        "states_dropped_by_the_writers": dropped,
        "late_ticks": late,
        "ticks": ticks,
        **ending,
        "fill": {
            "recordings_filled_and_complete": complete,
            "gaps": sum(c.get("gaps", 0) for c in checks),
            "states_filled": sum(c.get("filled", 0) for c in checks),
            "errors": [c["error"] for c in checks if not c["ok"] and "error" in c][:3],
        },
    }


def sigterm_phase(binary, sessions=50):
    srv = Server(binary)
    ids = recorded_sessions(srv, sessions)
    stalled = [WebSocket(srv.port, f"/v1/sessions/{ids[i % len(ids)]}/ws?frame_rate_hz=50&forces=true", src="127.0.6.1", rcvbuf=4096) for i in range(20)]
    hs = hogs(2)
    time.sleep(10)
    took = srv.stop(signal.SIGTERM, timeout=60)
    stop_hogs(hs)
    for w in stalled:
        w.close()
    left = [f for f in os.listdir(srv.folder) if f.endswith(".partial")]
    finished = [f for f in os.listdir(srv.folder) if f.endswith(".mcap")]
    checks = [fill_check(binary, os.path.join(srv.folder, f)) for f in finished]
    return {
        "sessions": sessions,
        "stalled_viewers": len(stalled),
        "exit_seconds": round(took, 2) if took is not None else "did not exit in 60 s",
        "exit_code": srv.proc.returncode,
        "recordings_finished": len(finished),
        "partial_files_left": len(left),
        "recordings_filled_and_complete": sum(c["ok"] and c["states"] == c["ticks"] // 5 for c in checks),
        "states_filled": sum(c.get("filled", 0) for c in checks),
    }


# ---------------------------------------------------------------- main


def machine():
    cpu = "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    with open("/proc/meminfo") as f:
        mem = int(f.readline().split()[1]) // 1024 // 1024
    return {"cpu": cpu, "cores": os.cpu_count(), "memory_gib": mem, "kernel": platform.release(), "fd_limit": resource.getrlimit(resource.RLIMIT_NOFILE)[1]}


PHASES = {
    "idle_flood": idle_flood,
    "slowloris": slowloris,
    "stalled_readers": stalled_readers,
    "command_flood": command_flood,
    "session_flood": session_flood,
    "hogs_recording_kill_9": hog_phase,
    # The same with the writers at SCHED_IDLE, which the hogs starve: the
    # recordings thin out, and the gaps are marked and filled.
    "hogs_idle_writers": lambda binary: hog_phase(binary, priority="idle", end="term"),
    "sigterm": sigterm_phase,
}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--server", default=os.path.join(ROOT, "target/release/formation-server"))
    ap.add_argument("--only", help="comma-separated phases: " + ", ".join(PHASES))
    ap.add_argument("--out", help="also write the JSON here")
    ap.add_argument("--keep", action="store_true", help="keep the servers' folders (recordings, logs) instead of removing them")
    a = ap.parse_args()
    if not os.path.exists(a.server):
        sys.exit(f"{a.server}: not found; run cargo build --release first")
    results = {"machine": machine(), "date": time.strftime("%Y-%m-%d")}
    for name, phase in PHASES.items():
        if a.only and name not in a.only.split(","):
            continue
        t = time.time()
        print(f"-- {name}", file=sys.stderr, flush=True)
        try:
            results[name] = phase(a.server)
        except Exception as e:  # a phase that breaks is a result too
            results[name] = {"error": f"{type(e).__name__}: {e}"}
        results[name]["phase_seconds"] = round(time.time() - t, 1)
        print(json.dumps({name: results[name]}), file=sys.stderr, flush=True)
    if a.keep:
        print("kept: " + " ".join(FOLDERS), file=sys.stderr)
    else:
        import shutil

        for f in FOLDERS:
            shutil.rmtree(f, ignore_errors=True)
    text = json.dumps(results, indent=2)
    print(text)
    if a.out:
        with open(a.out, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
