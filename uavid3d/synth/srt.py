"""The synthetic flight as a DJI-style ``.SRT`` flight record (docs/conventions.md, "Flight
records"): one subtitle per video frame with ``FrameCnt``, the frame's time and the GPS
position, relative (barometric) and absolute altitude, at DJI's precision (6 decimals of a
degree, 3 of a metre). The positions are the flight log's (:func:`.sensors.flight_log`), so the
CSV log and the SRT record are the same flight."""

from __future__ import annotations

from pathlib import Path

from ..store import atomic_write_bytes

__all__ = ["srt_text", "write_srt"]

_DATE = "2024-06-01"  # a fixed clock keeps the bytes reproducible


def _stamp(t: float) -> str:
    ms = int(round(t * 1000))
    h, rem = divmod(ms, 3_600_000)
    m, rem = divmod(rem, 60_000)
    s, ms = divmod(rem, 1000)
    return f"{h:02d}:{m:02d}:{s:02d},{ms:03d}"


def srt_text(rows: list[dict], fps: float) -> str:
    """The SRT of a flight log's frame rows (those naming an image ``NNNNNN.png``: video frame
    NNNNNN at ``NNNNNN / fps`` s); the take-off record (no image) is not part of a video."""
    dt = 1.0 / fps
    blocks = []
    for k, r in enumerate(row for row in rows if row["image"]):
        idx = int(Path(r["image"]).stem)
        t = idx * dt
        clock = 36000.0 + t  # 10:00:00 local time at the first frame
        hh, mm, ss = int(clock // 3600), int(clock % 3600 // 60), clock % 60
        blocks.append(
            f"{k + 1}\n{_stamp(t)} --> {_stamp(t + dt)}\n"
            f'<font size="28">FrameCnt: {idx + 1}, DiffTime: {round(dt * 1000)}ms\n'
            f"{_DATE} {hh:02d}:{mm:02d}:{ss:06.3f}\n"
            f"[iso: 100] [shutter: 1/1000.0] [fnum: 2.8] [ev: 0] [color_md: default] "
            f"[focal_len: 24.00] [latitude: {float(r['lat']):.6f}] [longitude: {float(r['lon']):.6f}] "
            f"[rel_alt: {float(r['rel_alt_m']):.3f} abs_alt: {float(r['abs_alt_m']):.3f}] "
            f"[ct: 5500] </font>\n"
        )
    return "\n".join(blocks)


def write_srt(rows: list[dict], path: Path, fps: float) -> None:
    atomic_write_bytes(path, srt_text(rows, fps).encode())
