#!/usr/bin/env python3
"""Independent R2R scorer (standard library only), transcribed from the official R2R
evaluation script (Matterport3DSimulator tasks/R2R/eval.py: NE, OSR, TL, SR, SPL) and the
nDTW / SDTW / CLS reference code used by HAMT and DUET. The integration tests compare
`vlngpt eval-preds` against it episode by episode.

usage: r2r_eval_reference.py DATA_DIR SPLIT PREDS.json  -> JSON {instr_id: {metric: value}}
"""
import heapq
import json
import math
import os
import sys

ERROR_MARGIN = 3.0


def load_distances(data_dir, scan):
    with open(os.path.join(data_dir, "connectivity", f"{scan}_connectivity.json")) as f:
        recs = json.load(f)
    pos, adj = {}, {}
    for r in recs:
        if r["included"]:
            p = r["pose"]
            pos[r["image_id"]] = (p[3], p[7], p[11])
            adj[r["image_id"]] = []
    for i, r in enumerate(recs):
        if not r["included"]:
            continue
        for j, u in enumerate(r["unobstructed"]):
            if u and recs[j]["included"]:
                a, b = r["image_id"], recs[j]["image_id"]
                adj[a].append((b, math.dist(pos[a], pos[b])))
    dist = {}
    for s in adj:
        d = {s: 0.0}
        heap = [(0.0, s)]
        while heap:
            du, u = heapq.heappop(heap)
            if du > d.get(u, math.inf):
                continue
            for v, w in adj[u]:
                if du + w < d.get(v, math.inf):
                    d[v] = du + w
                    heapq.heappush(heap, (du + w, v))
        dist[s] = d
    return dist


def ndtw(distance, prediction, reference):
    m = [[math.inf] * (len(reference) + 1) for _ in range(len(prediction) + 1)]
    m[0][0] = 0
    for i in range(1, len(prediction) + 1):
        for j in range(1, len(reference) + 1):
            best_previous_cost = min(m[i - 1][j], m[i][j - 1], m[i - 1][j - 1])
            cost = distance[prediction[i - 1]][reference[j - 1]]
            m[i][j] = cost + best_previous_cost
    dtw = m[len(prediction)][len(reference)]
    return math.exp(-dtw / (ERROR_MARGIN * len(reference)))


def cls(distance, prediction, reference):
    def length(nodes):
        return sum(distance[a][b] for a, b in zip(nodes[:-1], nodes[1:]))

    coverage = sum(math.exp(-min(distance[u][v] for v in prediction) / ERROR_MARGIN) for u in reference) / len(reference)
    expected = coverage * length(reference)
    score = expected / (expected + abs(expected - length(prediction)))
    return coverage * score


def main():
    data_dir, split, preds_path = sys.argv[1:4]
    with open(os.path.join(data_dir, "tasks", f"R2R_{split}.json")) as f:
        gt = {item["path_id"]: item for item in json.load(f)}
    with open(preds_path) as f:
        results = json.load(f)
    distances = {}
    out = {}
    for item in results:
        instr_id = item["instr_id"]
        g = gt[int(instr_id.split("_")[0])]
        scan = g["scan"]
        if scan not in distances:
            distances[scan] = load_distances(data_dir, scan)
        d = distances[scan]
        path = [p[0] for p in item["trajectory"]]
        start, goal = g["path"][0], g["path"][-1]
        assert start == path[0], "Result trajectories should include the start position"
        nav_error = d[path[-1]][goal]
        oracle_error = min(d[v][goal] for v in path)
        tl = sum(d[a][b] for a, b in zip(path[:-1], path[1:]))
        sp = d[start][goal]
        success = nav_error < ERROR_MARGIN
        if success:
            spl = sp / max(tl, sp) if sp > 0 else (1 if tl == 0 else 0)
        else:
            spl = 0
        n = ndtw(d, path, g["path"])
        out[instr_id] = {
            "trajectory_length": tl,
            "nav_error": nav_error,
            "oracle_error": oracle_error,
            "success": float(success),
            "oracle_success": float(oracle_error < ERROR_MARGIN),
            "spl": spl,
            "ndtw": n,
            "sdtw": float(success) * n,
            "cls": cls(d, path, g["path"]),
        }
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main()
