#!/usr/bin/env python3
"""Memory and fairness of `voxwarp serve` under hostile and crowded clients (issue 17).

Starts its own server (release build), reads its resident memory from /proc, and runs:
  flood    N connections, each claiming a 60 MiB Hello and streaming bytes into it;
  stalled  20 clients that finish the handshake, start a 60 KiB message, send 8 KiB, and stall;
  crowd    64 clients asking for 64x64 stereo frames at once, for a few seconds.
Prints a markdown table; --json FILE writes the figures. Standard library only.

  scripts/hostile.py [--flood 300] [--json out/hostile.json]
"""
import argparse, json, os, socket, struct, subprocess, sys, threading, time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.join(ROOT, "target", "release", "voxwarp")


def rss_mb(pid):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return 0.0


def frame(kind, header, blobs=b""):
    h = json.dumps(header).encode()
    body = bytes([kind]) + struct.pack("<I", len(h)) + h + blobs
    return struct.pack("<I", len(body)) + body


def hello():
    return frame(1, {"version": 1, "client": "hostile.py", "token": None})


def request(ts, size):
    # An orbit camera at 2.3 units looking at the origin, 45° field of view; both eyes alike.
    f = 1 / 0.41421356
    view = [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, -2.3, 1]
    near, far = 0.1, 10.0
    proj = [f, 0, 0, 0, 0, f, 0, 0, 0, 0, far / (near - far), -1, 0, 0, near * far / (near - far), 0]
    vp = {"l": 0.0, "b": 0.0, "w": float(size), "h": float(size)}
    eyes = [{"eye": e, "view": view, "proj": proj, "viewport": vp} for e in ("Left", "Right")]
    return frame(5, {"timestamp_ns": ts, "request": ts, "eyes": eyes, "heuristic": "Entry"})


def read_exact(s, n):
    buf = bytearray()
    while len(buf) < n:
        chunk = s.recv(n - len(buf))
        if not chunk:
            raise ConnectionError("closed")
        buf += chunk
    return bytes(buf)


def read_message(s):
    n = struct.unpack("<I", read_exact(s, 4))[0]
    body = read_exact(s, n)
    return body[0], body


def closed_within(s, seconds):
    s.settimeout(seconds)
    t = time.time()
    try:
        while s.recv(65536):
            pass
        return time.time() - t
    except (socket.timeout, TimeoutError):
        return None
    except OSError:
        return time.time() - t


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--flood", type=int, default=300)
    ap.add_argument("--crowd", type=int, default=64)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--json")
    a = ap.parse_args()
    port = 7400 + os.getpid() % 500
    server = subprocess.Popen(
        [BIN, "serve", "--bind", f"127.0.0.1:{port}", "--volume", "builtin:sphere:32", "--tf", "iso",
         "--max-clients", "100", "--no-announce"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        server.stdout.readline()
        addr = ("127.0.0.1", port)
        # One warm-up session: the scene is loaded and cached before idle is measured.
        s = socket.create_connection(addr)
        s.sendall(hello())
        read_message(s)
        s.sendall(request(1, 64))
        read_message(s)
        s.close()
        time.sleep(0.5)
        idle = rss_mb(server.pid)
        out = {"idle_mb": idle}

        # flood: a 60 MiB claim, then bytes into it, from every connection at once.
        peak, refused = idle, 0
        socks = []
        for _ in range(a.flood):
            c = socket.create_connection(addr)
            c.sendall(struct.pack("<I", 60 << 20) + bytes([1]) + b"x" * 65536)
            socks.append(c)
            peak = max(peak, rss_mb(server.pid))
        for c in socks:
            refused += closed_within(c, 2.0) is not None
            c.close()
        peak = max(peak, rss_mb(server.pid))
        out["flood"] = {"connections": a.flood, "refused": refused, "peak_above_idle_mb": peak - idle}

        # stalled: past the handshake, a message begun and never finished.
        socks, drops = [], []
        for _ in range(20):
            c = socket.create_connection(addr)
            c.sendall(hello())
            read_message(c)
            c.sendall(struct.pack("<I", 60 << 10) + bytes([5]) + b" " * (8 << 10))
            socks.append(c)
        start = time.time()
        for c in socks:
            d = closed_within(c, 30.0)
            drops.append(None if d is None else time.time() - start)
            c.close()
        time.sleep(0.5)
        out["stalled"] = {
            "clients": 20,
            "dropped": sum(d is not None for d in drops),
            "last_drop_s": max(d for d in drops if d is not None) if any(drops) else None,
            "after_above_idle_mb": rss_mb(server.pid) - idle,
        }

        # crowd: every client keeps a request waiting and counts its pairs.
        counts = [0] * a.crowd
        stop = time.time() + a.seconds
        peak = [rss_mb(server.pid)]

        def client(k):
            c = socket.create_connection(addr)
            c.sendall(hello())
            read_message(c)
            ts = 1
            c.sendall(request(ts, 64))
            while time.time() < stop:
                kind, _ = read_message(c)
                if kind == 6:
                    counts[k] += 1
                    ts += 1
                    c.sendall(request(ts, 64))
            c.close()

        threads = [threading.Thread(target=client, args=(k,)) for k in range(a.crowd)]
        for t in threads:
            t.start()
        while any(t.is_alive() for t in threads):
            peak[0] = max(peak[0], rss_mb(server.pid))
            time.sleep(0.05)
        srt = sorted(counts)
        median = srt[len(srt) // 2]
        out["crowd"] = {
            "clients": a.crowd,
            "seconds": a.seconds,
            "pairs_min": srt[0],
            "pairs_median": median,
            "slowest_over_median": srt[0] / median if median else 0.0,
            "peak_above_idle_mb": peak[0] - idle,
        }
    finally:
        server.terminate()
        server.wait()

    f, s, c = out["flood"], out["stalled"], out["crowd"]
    print(f"## voxwarp serve under hostile clients (idle {idle:.1f} MB)\n")
    print("| case | clients | result | memory above idle |")
    print("|---|---|---|---|")
    print(f"| 60 MiB Hello claims | {f['connections']} | {f['refused']} cut off | peak {f['peak_above_idle_mb']:.1f} MB |")
    print(f"| stalled after the handshake | {s['clients']} | {s['dropped']} dropped, the last at {s['last_drop_s']:.2f} s | after {s['after_above_idle_mb']:.1f} MB |")
    print(f"| 64x64 stereo, all at once, {c['seconds']:.0f} s | {c['clients']} | pairs min {c['pairs_min']}, median {c['pairs_median']} (slowest {c['slowest_over_median']:.2f} × median) | peak {c['peak_above_idle_mb']:.1f} MB |")
    if a.json:
        os.makedirs(os.path.dirname(os.path.abspath(a.json)), exist_ok=True)
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=2)


if __name__ == "__main__":
    sys.exit(main())
