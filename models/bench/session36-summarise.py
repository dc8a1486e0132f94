#!/usr/bin/env python3
"""Per-round PyTorch-over-vips ratios from models/bench/session36-anytop-torch.txt.

Usage: python3 models/bench/session36-summarise.py models/bench/session36-anytop-torch.txt
"""
import re
import statistics
import sys

ROWS = {
    "10 poses DDPM-100": "10 poses DDPM-100",
    "10 poses DDIM-25": "10 poses DDIM-25",
    "1": "batch 1 DDIM-25",
    "8": "batch 8 DDIM-25",
    "32": "batch 32 DDIM-25",
    "128": "batch 128 DDIM-25",
}
ANCHORS = {"10 poses DDPM-100": 1.29, "10 poses DDIM-25": 0.32}

def main(path):
    arm, rounds = None, []
    for line in open(path, encoding="utf-8"):
        m = re.match(r"== (vips AnyTop|PyTorch eager AnyTop|shipped)", line)
        if m:
            arm = m.group(1)
            if arm == "vips AnyTop":
                rounds.append({"vips": {}, "torch": {}, "shipped": {}})
            continue
        key = {"vips AnyTop": "vips", "PyTorch eager AnyTop": "torch", "shipped": "shipped"}.get(arm)
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if key and len(cells) >= 2 and rounds:
            name = cells[0]
            if key == "vips" and name in ROWS:
                name = ROWS[name]
            try:
                rounds[-1][key][name] = float(cells[1])
            except ValueError:
                pass
    print("| measurement | vips s (rounds) | PyTorch s (rounds) | PyTorch ÷ vips (rounds) | median ratio |")
    print("|---|---|---|---|---|")
    for name in ROWS.values():
        v = [r["vips"][name] for r in rounds]
        t = [r["torch"][name] for r in rounds]
        q = [b / a for a, b in zip(v, t)]
        fmt = lambda xs, p: " / ".join(f"{x:.{p}f}" for x in xs)
        print(f"| {name} | {fmt(v, 4)} | {fmt(t, 4)} | {fmt(q, 2)} | {statistics.median(q):.2f} |")
    for name, anchor in ANCHORS.items():
        v = [r["vips"][name] for r in rounds]
        print(f"issue anchor {name} {anchor} s: vips is {anchor / statistics.median(v):.2f}x faster (median of rounds)")
    b128 = [r["vips"]["batch 128 DDIM-25"] for r in rounds]
    print(f"issue anchor 34 poses/s at batch 128: vips {statistics.median([128 / s for s in b128]):.1f} poses/s")
    for name in ["10 poses DDPM-100, bone guidance (default)", "10 poses DDIM-25, bone guidance (default)",
                 "10 poses DDPM-100", "10 poses DDIM-25"]:
        s = [r["shipped"][name] for r in rounds]
        print(f"shipped {name}: {' / '.join(f'{x:.3f}' for x in s)} s, median {statistics.median(s):.3f}")

if __name__ == "__main__":
    main(sys.argv[1])
