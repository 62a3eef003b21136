#!/usr/bin/env python3
"""The figure of docs/scaling.md: the measured work and traffic per rank against P, and the
projection's strong and weak scaling beside them (docs/figures/scaling_per_rank.png).

It reads the tables that scripts/scaling.py wrote into docs/scaling.md, which are the record of
the measurement (its JSON files stay in the machine's work folder), so it draws the same figure
from a clean checkout; scripts/scaling.py calls it after writing the document.

    python3 scripts/scaling_figure.py [--doc docs/scaling.md] [--out docs/figures/scaling_per_rank.png]
"""
from __future__ import annotations

import argparse
import os
import re

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PHASES = ("flow KSP", "mechanics SNES", "trapping")


def _tables(text: str) -> list[tuple[str, list[str], list[list[str]]]]:
    """Every markdown table of ``text``: (the heading above it, its header cells, its rows)."""
    out, heading, lines = [], "", text.splitlines()
    k = 0
    while k < len(lines):
        line = lines[k]
        if line.startswith("#"):
            heading = line.lstrip("#").strip()
        if line.startswith("|") and k + 1 < len(lines) and set(lines[k + 1].replace("|", "").strip()) <= set("-: "):
            header = [c.strip() for c in line.strip("|").split("|")]
            rows, k = [], k + 2
            while k < len(lines) and lines[k].startswith("|"):
                rows.append([c.strip() for c in lines[k].strip("|").split("|")])
                k += 1
            out.append((heading, header, rows))
            continue
        k += 1
    return out


def _number(cell: str) -> float:
    try:
        return float(cell)
    except ValueError:
        return float("nan")


def read(doc: str) -> dict:
    """The counts per (N, phase) against P, and the projection's strong and weak scaling rows."""
    with open(doc) as fh:
        text = fh.read()
    counts, strong, weak = {}, [], []
    for heading, header, rows in _tables(text):
        match = re.match(r"N = (\d+) \(", heading)
        if match and header[:2] == ["phase", "P"]:
            col = {name: header.index(name) for name in ("max flops per rank", "bytes per rank", "messages")}
            for row in rows:
                key = (int(match.group(1)), row[0])
                entry = counts.setdefault(key, {"P": [], "flops": [], "bytes": [], "messages": []})
                entry["P"].append(int(row[1]))
                entry["flops"].append(_number(row[col["max flops per rank"]]))
                entry["bytes"].append(_number(row[col["bytes per rank"]]))
                entry["messages"].append(_number(row[col["messages"]]))
        elif heading.startswith("Projection") and "parallel efficiency" in header:
            strong += [(int(r[0]), int(r[1]), _number(r[4]), _number(r[5])) for r in rows]
        elif heading.startswith("Projection") and header[:2] == ["N", "P"] and "efficiency" in header:
            weak += [(int(r[0]), int(r[1]), _number(r[2]), _number(r[3])) for r in rows]
    if not counts:
        raise SystemExit(f"{doc}: no table of counts per phase (is it scripts/scaling.py's output?)")
    return {"counts": counts, "strong": strong, "weak": weak}


def draw(data: dict, out: str) -> str:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    counts = data["counts"]
    ns = sorted({n for n, _ in counts})
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
    ax = axes[0]
    for n, style in zip(ns, ("o-", "s--", "^:")):
        for phase, colour in zip(PHASES[:2], ("C0", "C1")):
            e = counts.get((n, phase))
            if e and e["flops"][0] > 0:
                ax.loglog(e["P"], e["flops"], style, color=colour, label=f"{phase}, N = {n}")
                ax.loglog(e["P"], [e["flops"][0] * e["P"][0] / p for p in e["P"]], color=colour, lw=0.6, alpha=0.5)
    ax.set_xlabel("ranks P")
    ax.set_ylabel("flops of the busiest rank per step")
    ax.set_title("work per rank (thin: ideal 1/P)")
    ax.legend(fontsize=7)
    ax = axes[1]
    for n, style in zip(ns, ("o-", "s--", "^:")):
        for phase, colour in zip(PHASES, ("C0", "C1", "C2")):
            e = counts.get((n, phase))
            if e:
                pts = [(p, b) for p, b in zip(e["P"], e["bytes"]) if p > 1 and b > 0]
                if pts:
                    ax.loglog(*zip(*pts), style, color=colour, label=f"{phase}, N = {n}")
    ax.set_xlabel("ranks P")
    ax.set_ylabel("bytes sent per rank per step")
    ax.set_title("traffic per rank")
    ax.legend(fontsize=7)
    ax = axes[2]
    for n in sorted({r[0] for r in data["strong"]}):
        rows = [r for r in data["strong"] if r[0] == n]
        ax.semilogx([r[1] for r in rows], [r[3] for r in rows], "o-", label=f"strong, N = {n}")
    if data["weak"]:
        ax.semilogx([r[1] for r in data["weak"]], [r[3] for r in data["weak"]], "s--k",
                    label="weak, N^2/P = 512^2/4")
    ax.set_ylim(0, 1.05)
    ax.set_xlabel("ranks P")
    ax.set_ylabel("parallel efficiency (model)")
    ax.set_title("projection from the counts")
    ax.legend(fontsize=7)
    ps = sorted({p for e in counts.values() for p in e["P"]})
    for k, a in enumerate(axes):
        ticks = ps if k < 2 else sorted({r[1] for r in data["strong"] + data["weak"]})
        a.set_xticks([p for p in ticks if k != 1 or p > 1])
        a.set_xticklabels([str(p) for p in ticks if k != 1 or p > 1])
        a.minorticks_off()
    fig.tight_layout()
    os.makedirs(os.path.dirname(out), exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--doc", default=os.path.join(ROOT, "docs", "scaling.md"))
    ap.add_argument("--out", default=os.path.join(ROOT, "docs", "figures", "scaling_per_rank.png"))
    args = ap.parse_args()
    print(draw(read(args.doc), args.out))


if __name__ == "__main__":
    main()
