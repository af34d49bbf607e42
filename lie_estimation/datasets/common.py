"""Pieces shared by the dataset importers: the static sensor transform, the parameter file, stamps."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Union

import numpy as np

from ..io import bagio
from ..io.atomic import write_text
from ..io.messages import MessageTypes, header_message
from ..lie.se2 import SE2
from ..lie.se3 import SE3

__all__ = ["TF_STATIC_TOPIC", "TF_MESSAGE", "stamps_ns", "tf_static_message", "write_params", "check_mat"]

TF_STATIC_TOPIC = "/tf_static"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"


def check_mat(path: Union[str, Path], required: tuple) -> dict:
    """Load a MATLAB v5 file with scipy and check that it holds the ``required`` variables."""
    from scipy.io import loadmat

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"dataset file not found: {path}")
    with open(path, "rb") as f:
        head = f.read(128)
    if head[:6] != b"MATLAB" or b"7.3" in head[:20]:
        raise ValueError(f"{path}: not a MATLAB v5 .mat file (v7.3/HDF5 files are not supported)")
    data = loadmat(str(path))
    missing = [k for k in required if k not in data]
    if missing:
        raise ValueError(f"{path}: missing variable(s) {', '.join(missing)}; is this the right dataset file?")
    return data


def start_import(outdir: Union[str, Path], t: np.ndarray, steps: Any) -> tuple[Path, int, np.ndarray, MessageTypes]:
    """What every importer starts with: the output folder (created), the number of steps kept (all, or the first
    ``steps``), their stamps in ns and the rosbags message types to write with."""
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    K = t.shape[0] if steps is None else min(int(steps), t.shape[0])
    return out, K, stamps_ns(t[:K]), MessageTypes.rosbags(bagio.typestore())


def stamps_ns(t: Any, offset_s: float = 0.0) -> np.ndarray:
    """Seconds -> integer nanoseconds (rounded, so that a 0.1 s grid stays exact)."""
    return np.round((np.asarray(t, dtype=np.float64).reshape(-1) + offset_s) * 1e9).astype(np.int64)


def tf_static_message(S: Union[SE2, SE3], stamp_ns: int, parent: str, child: str, types: MessageTypes) -> Any:
    """tf2_msgs/TFMessage with the one transform parent -> child (the sensor pose S in the body frame)."""
    S3 = S if isinstance(S, SE3) else _se2_to_se3(S)
    x, y, z, qx, qy, qz, qw = S3.params.tolist()
    V = types["geometry_msgs/msg/Vector3"]
    Q = types["geometry_msgs/msg/Quaternion"]
    tr = types["geometry_msgs/msg/Transform"](translation=V(x=x, y=y, z=z), rotation=Q(x=qx, y=qy, z=qz, w=qw))
    ts = types["geometry_msgs/msg/TransformStamped"](
        header=header_message(stamp_ns, parent, types), child_frame_id=child, transform=tr
    )
    return types[TF_MESSAGE](transforms=[ts])


def _se2_to_se3(S: SE2) -> SE3:
    x, y, c, s = S.params.tolist()
    h = np.arctan2(s, c) / 2.0
    return SE3(np.array([x, y, 0.0, 0.0, 0.0, np.sin(h), np.cos(h)]))


def write_params(path: Union[str, Path], params: dict, header: str, overwrite: bool = True) -> None:
    """A replay parameter YAML (keys of ``replay.ReplayParams`` only) with a comment header (written atomically)."""
    import yaml

    body = yaml.safe_dump(params, sort_keys=False, default_flow_style=None)
    lines = "".join(f"# {line}\n" if line else "#\n" for line in header.splitlines())
    write_text(path, lines + body, overwrite=overwrite)


def open_writer(path: Path, overwrite: bool) -> bagio.BagWriter:
    return bagio.BagWriter(path, overwrite=overwrite)
