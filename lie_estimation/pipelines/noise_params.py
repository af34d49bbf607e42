"""The noise scales and the innovation whiteness at the end of a run: replay's report lines, and the params file
that freezes the adapted noise (``localisation replay --write-params OUT.yaml``).

The frozen file is the input ``--params`` file's mapping (or an empty one) with ``noise_adaptation: none`` and
``odometry_noise_scale`` / ``landmark_noise_scale`` set to the scales in use at the end of the run
(:mod:`lie_estimation.filter.adaptation`): replayed with it, the filter runs with those noise values from the start.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

from ..filter.whiteness import format_whiteness
from ..io.atomic import write_text
from ..io.yamlio import load_yaml

__all__ = ["noise_lines", "frozen_params", "write_params"]


def noise_lines(summary: Optional[dict]) -> list[str]:
    """The report's lines: the scales in use (adapted or fixed) and each landmark sensor's whiteness."""
    if summary is None:
        return []
    a = summary["adaptation"]
    method = a["method"] if a["method"] == a["resolved_method"] else f"{a['method']} ({a['resolved_method']})"
    scales = ", ".join(f"{k} {v:.4g}" for k, v in a["landmark_noise_scale"].items()) or "no landmark update"
    head = "adapted" if a["resolved_method"] != "none" else "fixed"
    lines = [f"noise scales ({head}; noise_adaptation {method}): odometry {a['odometry_noise_scale']:.4g}, "
             f"landmarks {scales}", "innovation whiteness (no ground truth needed):"]
    lines += ["  " + line for line in format_whiteness(summary["whiteness"])] or ["  no landmark update"]
    return lines


def frozen_params(summary: dict, params_path: Optional[str | Path] = None) -> dict:
    """The parameter mapping that freezes the scales of ``summary`` (module docstring); ValueError when the run
    had landmark readings of several models (one ``landmark_noise_scale`` cannot hold their different scales)."""
    data: dict[str, Any] = {}
    if params_path is not None:
        loaded, _ = load_yaml(Path(params_path), "parameter file")
        data = dict(loaded or {})
    a = summary["adaptation"]
    landmark = a["landmark_noise_scale"]
    if len(set(landmark.values())) > 1:
        raise ValueError(f"--write-params: the landmark models {', '.join(landmark)} have different scales; "
                         "landmark_noise_scale holds one")
    data["noise_adaptation"] = "none"
    data["odometry_noise_scale"] = float(a["odometry_noise_scale"])
    if landmark:
        data["landmark_noise_scale"] = float(next(iter(landmark.values())))
    return data


def write_params(path: str | Path, data: dict, *, overwrite: bool = False) -> None:
    """Write a parameter mapping as YAML, atomically (:func:`lie_estimation.io.atomic.write_text`)."""
    import yaml  # deferred: yaml

    text = ("# written by `localisation replay --write-params`: the input parameters with the noise scales in use "
            "at the end of the run, frozen\n" + yaml.safe_dump(data, sort_keys=False, default_flow_style=False))
    write_text(path, text, overwrite=overwrite)
