"""The build cost curve's table (Markdown) and figure (matplotlib, Agg), from the result of
:func:`uavid3d.perf.build_curve.build_curve`."""

from __future__ import annotations

from pathlib import Path

from .build_curve import whole_cpu_s_per_frame

__all__ = ["markdown_table", "plot_curve", "target_lines"]

_STYLE = {"global": "-", "incremental": "--"}
_MARK = {"global": "o", "incremental": "s"}


def _f(v, fmt: str = "{:.3f}") -> str:
    return "-" if v is None else fmt.format(v)


def _cost_line(r: dict, stages: list[str]) -> str:
    n = r["frames"]
    per = [_f(r["stages"][s]["seconds"] / n) if s in r["stages"] else "-" for s in stages]
    ce = r.get("camera_error_m") or {}
    reg = "-" if "registered" not in r else (f"{r['registered']}/{r['frames_built']} "
                                             f"({100 * r['registered_fraction']:.1f} %)")  # fmt: skip
    notes = r.get("error") or ("" if r["complete"] else "incomplete")
    qa = [q for s in r["stages"].values() for q in s.get("qa_failures", [])]
    notes = "; ".join(x for x in [notes, *(f"QA: {q}" for q in qa)] if x)
    return (f"| {r['mapper']} | {n} | " + " | ".join(per) + f" | {_f(r['whole_s_per_frame'])} | "
            f"{_f(whole_cpu_s_per_frame(r))} | {reg} | "
            f"{_f(ce.get('median'))} | {_f(ce.get('p90'))} | {_f(ce.get('max'))} | {notes} |")  # fmt: skip


def target_lines(res: dict) -> list[str]:
    """One sentence per mapper with two or more complete sizes: the cost ratio and the targets."""
    out = []
    for mapper, s in res["summary"].items():
        top = next(
            r
            for r in res["rows"]
            if r["mapper"] == mapper and r["frames"] == s["top_frames"] and r["complete"]
        )
        t, ce = s["targets"], top.get("camera_error_m") or {}
        yes = {True: "yes", False: "no", None: "not measured"}
        reg = top.get("registered_fraction")
        out.append(f"**{mapper} mapper**: whole-build cost per frame at {s['top_frames']} frames / at "
                   f"{s['ref_frames']} frames = {_f(s['ratio'], '{:.2f}')} in wall seconds, "
                   f"{_f(s.get('cpu_ratio'), '{:.2f}')} in CPU seconds (at most 2: {yes[t['ratio_at_most_2']]} / "
                   f"{yes[t.get('cpu_ratio_at_most_2')]}); registered {_f(None if reg is None else 100 * reg, '{:.1f}')} % "
                   f"at {s['top_frames']} (>= 95 %: {yes[t['registered_at_least_95pct']]}); camera centres within "
                   f"{_f(ce.get('max'))} m of the truth (all within 0.1 m: {yes[t['all_centres_within_0.1m']]}).")  # fmt: skip
    return out


def markdown_table(res: dict) -> str:
    """Two tables (cost + accuracy; peak memory), one line per mapper and size, then the
    ratio and targets per mapper."""
    stages = res["stages"]
    lines = [f"Build cost curve: scene {res['scene']} (preset {res['preset']}, seed {res['seed']}, "
             f"{res['size'][0]}x{res['size'][1]}"
             + (f", dense.fusion_upsample {res['fusion_upsample']}" if res.get("fusion_upsample") else "")
             + "), frames per scene; seconds per frame per stage are the build "
             "records' wall clock divided by the frames; camera centres against the synthetic truth after "
             "georeferencing.", "",
             "| mapper | frames | " + " | ".join(f"{s} s/frame" for s in stages)
             + " | whole s/frame | whole CPU s/frame | registered | camera median (m) | camera p90 (m) | camera max (m) | notes |",
             "|" + "---|" * (len(stages) + 9)]  # fmt: skip
    lines += [_cost_line(r, stages) for r in res["rows"]]
    lines += ["", f"Peak memory per stage (MB): {res['memory_method']}.", "",
              "| mapper | frames | " + " | ".join(stages) + " | max |", "|" + "---|" * (len(stages) + 3)]  # fmt: skip
    for r in res["rows"]:
        mem = [
            _f(r["stages"][s].get("peak_mb"), "{:.0f}") if s in r["stages"] else "-" for s in stages
        ]
        lines.append(
            f"| {r['mapper']} | {r['frames']} | "
            + " | ".join(mem)
            + f" | {_f(r['peak_mb'], '{:.0f}')} |"
        )
    tl = target_lines(res)
    if tl:
        lines += [""] + tl
    return "\n".join(lines) + "\n"


def _series(res: dict, mapper: str, get) -> tuple[list, list]:
    xs, ys = [], []
    for r in sorted((r for r in res["rows"] if r["mapper"] == mapper), key=lambda r: r["frames"]):
        v = get(r)
        if v is not None:
            xs.append(r["frames"])
            ys.append(v)
    return xs, ys


def plot_curve(res: dict, path: str | Path) -> Path:
    """A 2x2 figure: seconds per frame per stage and whole build; peak memory per stage;
    camera-centre error (median, max); registration, against frames per scene (log x), one line
    style per mapper."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..store import atomic_write_bytes

    stages = res["stages"]
    colors = {s: f"C{i}" for i, s in enumerate(stages)}
    fig, ax = plt.subplots(2, 2, figsize=(13, 9))
    for j, m in enumerate(res["mappers"]):
        ls, mk = _STYLE.get(m, ":"), _MARK.get(m, "^")
        first = j == 0  # colours (stages) labelled once; line styles (mappers) on the last panel
        for s in stages:
            per = _series(
                res,
                m,
                lambda r, s=s: (
                    r["stages"][s]["seconds"] / r["frames"] if s in r["stages"] else None
                ),
            )
            ax[0, 0].plot(*per, ls, marker=mk, color=colors[s], label=s if first else None, ms=4)
            mem = _series(res, m, lambda r, s=s: r["stages"].get(s, {}).get("peak_mb"))
            ax[0, 1].plot(*mem, ls, marker=mk, color=colors[s], label=s if first else None, ms=4)
        ax[0, 0].plot(*_series(res, m, lambda r: r["whole_s_per_frame"] if r["complete"] else None), ls,
                      marker=mk, color="k", lw=2.5, label="whole build" if first else None)  # fmt: skip
        for key, c in (("median", "C0"), ("max", "C3")):
            ax[1, 0].plot(*_series(res, m, lambda r, k=key: (r.get("camera_error_m") or {}).get(k)), ls, marker=mk,
                          color=c, label=key if first else None)  # fmt: skip
        reg = _series(
            res, m, lambda r: 100 * r["registered_fraction"] if "registered_fraction" in r else None
        )
        ax[1, 1].plot(*reg, ls, marker=mk, color="k", label=f"{m} mapper")
    ax[1, 0].axhline(0.1, color="0.5", lw=1, ls=":", label="0.1 m target")
    ax[1, 1].axhline(95, color="0.5", lw=1, ls=":", label="95 % target")
    titles = [("seconds per frame", "s / frame"), ("peak memory per stage", "MB"),
              ("camera centre error after georeferencing", "m"), ("registered frames", "%")]  # fmt: skip
    for a, (t, yl) in zip(ax.ravel(), titles, strict=True):
        a.set_xscale("log")
        a.set_xticks(res["sizes"], [str(n) for n in res["sizes"]])
        a.minorticks_off()
        a.set_title(t)
        a.set_xlabel("frames per scene")
        a.set_ylabel(yl)
        a.grid(alpha=0.3)
        if a.lines:
            a.legend(fontsize=7, ncol=2)
    for a in (ax[0, 0], ax[1, 0]):  # log y where there is data to scale
        if any(
            len(ln.get_ydata()) and min(ln.get_ydata()) > 0
            for ln in a.lines
            if ln.get_label() != "0.1 m target"
        ):
            a.set_yscale("log")
    names = {"-": "solid", "--": "dashed", ":": "dotted"}
    styles = ", ".join(f"{names[_STYLE.get(m, ':')]}: {m} mapper" for m in res["mappers"])
    size = f"{res['size'][0]}x{res['size'][1]}"
    fig.suptitle(f"uavid3d perf --build: {res['scene']} at {size} (seed {res['seed']}); {styles}")
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(Path(path), buf.getvalue())
    return Path(path)
