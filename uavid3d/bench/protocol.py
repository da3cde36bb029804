"""The versioned benchmark protocol of submissions, ``leaderboard/protocol.yaml``: its version,
the splits (calibrate on ``val``, score ``test``) and the scaling methods a submission may ask
for, each with its full parameter set. A submission names methods from it; the benchmark builds
them with exactly these parameters and its own calibration (docs/protocol.md). The facts of a
method (offline, GDEM tiles, calibration, fallback) stay on the scaling registry.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import InputError

__all__ = ["PROTOCOL_FILE", "BenchProtocol", "load_protocol", "default_params"]

# The repository's protocol file (the benchmark runs from a clone, as the demo does).
PROTOCOL_FILE = Path(__file__).resolve().parents[2] / "leaderboard" / "protocol.yaml"


@dataclass(frozen=True)
class BenchProtocol:
    """``methods``: name -> full parameter set (calibration excluded: the benchmark's own)."""

    version: str
    calibration_split: str
    score_split: str
    methods: dict = field(default_factory=dict)
    path: str = ""

    def allowed(self) -> list[str]:
        return sorted(self.methods)

    def check_names(self, names) -> list[str]:
        """Problems of a list of requested method names (specs and unknown names refused)."""
        bad = [n for n in names if not isinstance(n, str) or n not in self.methods]
        if not bad:
            return []
        return [f"scaling methods {bad} are not in the benchmark protocol {self.version} "
                f"(a submission names methods, never parameters; allowed: {', '.join(self.allowed())})"]  # fmt: skip

    def build(self, name: str, calibration=None):
        """The method ``name`` with the protocol's parameters and ``calibration``."""
        from ..scaling import get_method, method_info

        params = copy.deepcopy(self.methods[name])
        if method_info(name).needs_calibration:
            params["calibration"] = calibration
        return get_method(name, **params)


def load_protocol(path=None) -> BenchProtocol:
    """The protocol file (default :data:`PROTOCOL_FILE`), checked: every method is registered
    and takes the parameters listed."""
    import yaml

    from ..scaling import get_method, list_methods

    p = Path(path) if path is not None else PROTOCOL_FILE
    try:
        d = yaml.safe_load(p.read_text())
    except FileNotFoundError:
        raise InputError(f"{p}: benchmark protocol file missing (run from a clone of uavid3d)") from None
    except yaml.YAMLError as e:
        raise InputError(f"{p}: not valid YAML ({str(e).splitlines()[0]})") from None
    if not isinstance(d, dict) or not isinstance(d.get("methods"), dict) or "version" not in d:
        raise InputError(f"{p}: a protocol needs 'version' and a 'methods' mapping")
    methods = {}
    for name, params in d["methods"].items():
        if name not in list_methods():
            raise InputError(f"{p}: method {name!r} is not registered")
        params = dict(params or {})
        # Built once here so a bad parameter fails on load, not in the middle of a scoring.
        get_method(name, **_with_dummy_calibration(name, params))
        methods[name] = params
    return BenchProtocol(str(d["version"]), str(d.get("calibration_split", "val")),
                         str(d.get("score_split", "test")), methods, str(p))  # fmt: skip


def _with_dummy_calibration(name: str, params: dict) -> dict:
    from ..scaling import method_info
    from ..scaling.base import CALIBRATION_FORMAT

    if not method_info(name).needs_calibration:
        return copy.deepcopy(params)
    return {**copy.deepcopy(params),
            "calibration": {"format": CALIBRATION_FORMAT, "scale": 1.0, "shift": 0.0}}  # fmt: skip


def default_params(name: str) -> dict:
    """The registry defaults of method ``name`` as a protocol parameter set (calibration left
    out, tuples as lists): what ``uavid3d evaluate --methods NAME`` runs."""
    from ..scaling import get_method

    m = get_method(name, **_with_dummy_calibration(name, {}))
    return _plain(m.params())


def _plain(o):
    if isinstance(o, dict):
        return {k: _plain(v) for k, v in o.items() if k != "calibration"}
    if isinstance(o, (list, tuple)):
        return [_plain(v) for v in o]
    return o
