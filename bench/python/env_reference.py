#!/usr/bin/env python3
"""Plain-Python reference of the vlngpt environment step (standard library only).

It loads the R2R connectivity graphs, builds the same panoramic candidates (closest of
36 views, HAMT/EnvDrop style) and all-pairs shortest distances (Dijkstra), then steps a
batch of train episodes with uniformly random actions (a candidate or STOP) exactly as
vlngpt's BatchEnv does: move and face the candidate's view, record the trajectory, EnvDrop
reward, episode end at STOP or after max_steps actions, refill from a shuffled order.
Prints one JSON object with the step rate. Used by `vlngpt-bench` for the speed ratio.
"""
import argparse
import heapq
import json
import math
import os
import random
import sys
import time

VIEW_STEP = math.pi / 6


def wrap_signed(a):
    a = a % (2 * math.pi)
    return a - 2 * math.pi if a > math.pi else a


def closest_view(h, e):
    best, best_d = 0, float("inf")
    for v in range(36):
        dh = wrap_signed(h - (v % 12) * VIEW_STEP)
        de = e - (v // 12 - 1) * VIEW_STEP
        d = math.sqrt(dh * dh + de * de)
        if d < best_d:
            best, best_d = v, d
    return best


def load_scan(path):
    with open(path) as f:
        recs = json.load(f)
    ids, pos, idx = [], [], {}
    for r in recs:
        if r["included"]:
            idx[r["image_id"]] = len(ids)
            ids.append(r["image_id"])
            p = r["pose"]
            pos.append((p[3], p[7], p[11]))
    adj = [[] for _ in ids]
    for i, r in enumerate(recs):
        if not r["included"]:
            continue
        for j, u in enumerate(r["unobstructed"]):
            if u and recs[j]["included"]:
                a, b = idx[r["image_id"]], idx[recs[j]["image_id"]]
                adj[a].append((b, math.dist(pos[a], pos[b])))
    n = len(ids)
    dist = []
    for s in range(n):
        d = [float("inf")] * n
        d[s] = 0.0
        heap = [(0.0, s)]
        while heap:
            du, u = heapq.heappop(heap)
            if du > d[u]:
                continue
            for v, w in adj[u]:
                if du + w < d[v]:
                    d[v] = du + w
                    heapq.heappush(heap, (du + w, v))
        dist.append(d)
    cands = []
    for a in range(n):
        row = []
        for b, _ in adj[a]:
            dx, dy, dz = (pos[b][k] - pos[a][k] for k in range(3))
            h = math.atan2(dx, dy) % (2 * math.pi)
            e = math.atan2(dz, math.hypot(dx, dy))
            v = closest_view(h, e)
            row.append((b, v, h, e))
        row.sort(key=lambda c: (c[1], c[0]))
        cands.append(row)
    return idx, dist, cands


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data-dir", required=True)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--max-steps", type=int, default=15)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    t0 = time.perf_counter()
    scans = {}
    conn = os.path.join(args.data_dir, "connectivity")
    for name in sorted(os.listdir(conn)):
        if name.endswith("_connectivity.json"):
            scans[name[: -len("_connectivity.json")]] = load_scan(os.path.join(conn, name))
    build_s = time.perf_counter() - t0
    with open(os.path.join(args.data_dir, "tasks", "R2R_train.json")) as f:
        paths = json.load(f)
    episodes = []
    for p in paths:
        idx, _, _ = scans[p["scan"]]
        nodes = [idx[v] for v in p["path"]]
        for _ in p["instructions"]:
            episodes.append((p["scan"], nodes[0], nodes[-1], p["heading"]))

    rng = random.Random(args.seed)
    order = list(range(len(episodes)))
    rng.shuffle(order)
    cursor = [0]
    view_heading = [(v % 12) * VIEW_STEP for v in range(36)]
    view_elev = [(v // 12 - 1) * VIEW_STEP for v in range(36)]

    def new_slot():
        if cursor[0] == len(order):
            rng.shuffle(order)
            cursor[0] = 0
        scan, start, goal, heading = episodes[order[cursor[0]]]
        cursor[0] += 1
        _, dist, cands = scans[scan]
        h = (round((heading % (2 * math.pi)) / VIEW_STEP) % 12) * VIEW_STEP
        # [scan dist, cands, goal, vp, heading, elevation, trajectory, actions, last_dist, return]
        return [dist, cands, goal, start, h, 0.0, [(start, h, 0.0)], 0, dist[start][goal], 0.0]

    slots = [new_slot() for _ in range(args.batch)]
    steps = 0
    episodes_done = 0
    max_steps = args.max_steps
    t0 = time.perf_counter()
    deadline = t0 + args.seconds
    while True:
        for i in range(args.batch):
            s = slots[i]
            dist, cands = s[0], s[1]
            row = cands[s[3]]
            k = rng.randrange(len(row) + 1)
            if k == len(row):
                reward = 2.0 if dist[s[3]][s[2]] < 3.0 else -2.0
                done = True
            else:
                target, view = row[k][0], row[k][1]
                s[3] = target
                s[4] = view_heading[view]
                s[5] = view_elev[view]
                s[6].append((target, s[4], s[5]))
                d = dist[target][s[2]]
                progress = s[8] - d
                reward = 1.0 if progress > 0 else (-1.0 if progress < 0 else 0.0)
                s[8] = d
                done = False
            s[7] += 1
            s[9] += reward
            if s[7] >= max_steps:
                done = True
            if done:
                episodes_done += 1
                slots[i] = new_slot()
        steps += args.batch
        if (steps // args.batch) % 64 == 0 and time.perf_counter() >= deadline:
            break
    elapsed = time.perf_counter() - t0
    json.dump(
        {
            "implementation": "python",
            "python": sys.version.split()[0],
            "scans": len(scans),
            "build_seconds": build_s,
            "steps": steps,
            "episodes": episodes_done,
            "seconds": elapsed,
            "steps_per_second": steps / elapsed,
        },
        sys.stdout,
    )
    print()


if __name__ == "__main__":
    main()
