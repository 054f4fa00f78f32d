#!/usr/bin/env python3
"""How long a cluster takes to run a lost node's sessions elsewhere.

Starts nats-server (JetStream, a temporary store) and three release
nodes a, b, c; creates N sessions of the triangle preset at 50 Hz through
node a (placement spreads them), steers every tenth; waits AGE seconds;
then ends node b (``kill``: SIGKILL, ``term``: SIGTERM) and polls node
c's session list until every one of b's sessions runs on another node.

    python3 tools/cluster-failover.py 900 kill 10
    python3 tools/cluster-failover.py 900 term 60

Needs ``cargo build --release`` and nats-server on the PATH.
"""
import json, os, shutil, signal, socket, subprocess, sys, tempfile, time, urllib.request
B = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "target", "release", "formation-server")
N = int(sys.argv[1]); mode = sys.argv[2]; age = float(sys.argv[3])
def free():
    s = socket.socket(); s.bind(("127.0.0.1", 0)); p = s.getsockname()[1]; s.close(); return p
port = free(); d = tempfile.mkdtemp()
nats = subprocess.Popen(["nats-server", "-a", "127.0.0.1", "-p", str(port), "-js", "-sd", d + "/js"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
time.sleep(0.5)
nodes = {}
for n in "abc":
    p = subprocess.Popen([B, "--listen", "127.0.0.1:0", "--nats-url", f"nats://127.0.0.1:{port}", "--node-name", n, "--no-demo", "--no-record",
                          "--session-creates-per-second", "100000", "--max-sessions", "3000"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    line = p.stdout.readline(); nodes[n] = (p, line.split("listening on ")[1].strip())
def call(url, method="GET", body=None):
    req = urllib.request.Request(url, method=method, data=json.dumps(body).encode() if body is not None else None, headers={"content-type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=30) as r: return r.status, json.loads(r.read() or b"null")
    except urllib.error.HTTPError as e: return e.code, None
a = nodes["a"][1]
time.sleep(1.5)
owners = {}
for i in range(N):
    s, v = call(a + "/v1/sessions", "POST", {"preset": "paper-fig8b-triangle", "rate_hz": 50})
    owners[v["id"]] = v["node"]
    if i % 10 == 0:
        call(a + f"/v1/sessions/{v['id']}/leader", "PUT", {"mode": "go_to", "target": {"x": 30, "y": 10}})
victims = [i for i, n in owners.items() if n == "b"]
time.sleep(age)
t0 = time.time()
p = nodes["b"][0]
if mode == "kill": p.kill()
else: p.send_signal(signal.SIGTERM)
c = nodes["c"][1]
while True:
    s, lst = call(c + "/v1/sessions")
    if s == 200:
        where = {x["id"]: x["node"] for x in lst}
        moved = sum(1 for i in victims if where.get(i) not in (None, "b"))
        if moved == len(victims): break
    time.sleep(0.05)
t = time.time() - t0
rc = p.wait(); te = time.time() - t0
print(f"{mode}: {len(victims)} of {N} sessions (age {age:.0f} s at 50 Hz) running elsewhere after {t:.2f} s; node exited after {te:.2f} s (code {rc})")
for n, (q, _) in nodes.items():
    if q.poll() is None: q.kill()
nats.kill()
shutil.rmtree(d, ignore_errors=True)
