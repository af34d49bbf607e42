"""Writing outputs without ever losing a user's file: checked up front, staged next to the target, renamed in.

Every file the tools write (bags, TUM trajectories, plots, maps, parameter files, g2o graphs) goes through this
module:

* :class:`OutputPlan` checks every output of a command **before the work starts**: the directory exists and is
  writable, an existing path is replaced only with ``--force`` (and then only a file, or a bag the tools wrote —
  never a directory of other files), no output is, or lies inside, an input (by resolved path and inode, even
  with ``--force``), and no two outputs are the same path.
* :class:`Staged` (and :func:`atomic_open` / :func:`write_text` on top of it) writes into a hidden staging
  directory in the target's own directory (``.NAME.XXXX.partial``) and renames the result into place once it is
  complete, so the target is either its old self or the whole new output. On any exception — a full disk, a
  file-size limit, SIGINT, or SIGTERM turned into an exception by the CLI — the staging directory is removed and
  an I/O error is re-raised as :class:`OutputError` naming the target.
* A special file (``/dev/null``, ``/dev/stdout``, a FIFO) cannot be renamed onto; it is staged in the system
  temporary directory and copied into when complete.

Nothing survives SIGKILL or a power cut: a ``.NAME.*.partial`` directory left by one can be deleted.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import signal
import stat
import tempfile
from pathlib import Path
from typing import IO, Iterable, Iterator, Optional, Union

__all__ = ["OutputError", "OutputPlan", "Staged", "atomic_open", "write_text", "is_replaceable_bag", "STAGING_SUFFIX"]

PathLike = Union[str, "os.PathLike[str]"]

STAGING_SUFFIX = ".partial"
"""Suffix of the hidden staging directories (``.NAME.XXXX.partial``)."""


class OutputError(OSError):
    """An output that cannot or must not be written; the message is one line naming the path."""

    def __init__(self, message: str, err: int = 0) -> None:
        super().__init__(message)
        self.errno = err


# ---------------------------------------------------------------------------------------------------------------
# What may be replaced
# ---------------------------------------------------------------------------------------------------------------
def _is_stream(path: Path) -> bool:
    """A character device, FIFO or socket: written into, not renamed onto."""
    try:
        mode = path.stat().st_mode
    except OSError:
        return False
    return stat.S_ISCHR(mode) or stat.S_ISFIFO(mode) or stat.S_ISSOCK(mode)


def _bag_files(path: Path) -> Optional[set[str]]:
    """The names a rosbag2 directory may hold (metadata.yaml and its storage files), None if it is not one."""
    meta = path / "metadata.yaml"
    if not meta.is_file():
        return None
    import yaml

    try:
        info = yaml.safe_load(meta.read_text(encoding="utf-8"))["rosbag2_bagfile_information"]
        files = {Path(str(f)).name for f in info["relative_file_paths"]}
    except (OSError, UnicodeDecodeError, yaml.YAMLError, KeyError, TypeError):
        return None
    return files | {"metadata.yaml"}


def is_replaceable_bag(path: PathLike) -> tuple[bool, str]:
    """Whether ``--force`` may replace the existing ``path`` with a bag, and if not why (for the message).

    Replaceable: a regular file ending in ``.mcap``, or a rosbag2 directory holding ``metadata.yaml`` and only
    the storage files it lists (``.mcap``/``.db3``), nothing else — a bag the tools (or ``ros2 bag``) wrote.
    """
    p = Path(path)
    if p.is_symlink() or p.is_file():
        if p.suffix == ".mcap":
            return True, ""
        return False, "is a file, not a bag"
    if not p.is_dir():
        return False, "is not a regular file or directory"
    allowed = _bag_files(p) or set()  # an empty directory holds nothing to lose
    storage = {n for n in allowed if Path(n).suffix in (".mcap", ".db3")} | {"metadata.yaml"}
    others = sorted(e.name for e in p.iterdir() if e.name not in storage or e.is_symlink() or not e.is_file())
    if others:
        shown = ", ".join(others[:3]) + (", ..." if len(others) > 3 else "")
        return False, f"is a directory holding files other than a bag ({shown})"
    return True, ""


# ---------------------------------------------------------------------------------------------------------------
# Staging and renaming into place
# ---------------------------------------------------------------------------------------------------------------
@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """Hold SIGINT/SIGTERM while the target is swapped (a Python handler then runs after the swap, not inside)."""
    sigs = {signal.SIGINT, signal.SIGTERM}
    try:
        old = signal.pthread_sigmask(signal.SIG_BLOCK, sigs)
    except (AttributeError, OSError, ValueError):  # pragma: no cover - no pthread_sigmask
        yield
        return
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _fsync_tree(path: Path) -> None:
    files = [path] if path.is_file() else [f for f in path.rglob("*") if f.is_file()]
    for f in files:
        fd = os.open(f, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


class Staged:
    """A hidden staging directory next to ``target``; :meth:`commit` moves the finished output into place.

    Use as a context manager: write to :attr:`path` (or anything inside :attr:`dir` given to :meth:`commit`);
    leaving the block normally commits, an exception discards everything and an ``OSError`` is re-raised as
    :class:`OutputError` naming ``target``.

    Args:
        target: the output path.
        bag: the target is a bag (a ``.mcap`` file or a rosbag2 directory): an existing directory is replaced only
            if :func:`is_replaceable_bag` says so; otherwise an existing directory is never replaced.
        overwrite: replace an existing target (False: committing onto one that appeared meanwhile fails).
    """

    def __init__(self, target: PathLike, *, bag: bool = False, overwrite: bool = True) -> None:
        self.target = Path(target)
        self.bag = bag
        self.overwrite = overwrite
        self._stream = _is_stream(self.target)
        parent = Path(tempfile.gettempdir()) if self._stream else (self.target.parent or Path("."))
        try:
            self.dir = Path(tempfile.mkdtemp(prefix=f".{self.target.name}.", suffix=STAGING_SUFFIX, dir=parent))
        except OSError as err:
            raise self._error(err) from None
        self.path = self.dir / self.target.name
        """Where to write the output (a file, or a directory for a rosbag2 bag)."""
        self._done = False

    def __enter__(self) -> "Staged":
        return self

    def __exit__(self, exc_type: object, exc: Optional[BaseException], tb: object) -> None:
        if exc is None:
            self.commit()
            return
        self.discard()
        if isinstance(exc, OSError) and not isinstance(exc, OutputError) and self._ours(exc):
            raise self._error(exc) from None

    def _ours(self, err: OSError) -> bool:
        """The error is about the output (no file named, or a staged one), not about something read meanwhile."""
        names = [n for n in (err.filename, getattr(err, "filename2", None)) if n]
        return not names or any(Path(os.fsdecode(n)).resolve().is_relative_to(self.dir.resolve()) for n in names)

    def _error(self, err: OSError) -> OutputError:
        if isinstance(err, OutputError):
            return err
        why = err.strerror or str(err) or type(err).__name__
        return OutputError(f"cannot write {self.target}: {why}", err.errno or 0)

    def discard(self) -> None:
        """Remove everything staged; idempotent."""
        self._done = True
        shutil.rmtree(self.dir, ignore_errors=True)

    def commit(self, src: Optional[PathLike] = None) -> None:
        """Move ``src`` (default :attr:`path`) onto the target, then remove the staging directory."""
        if self._done:
            return
        src = Path(src) if src is not None else self.path
        try:
            if not src.exists():
                raise OutputError(f"cannot write {self.target}: nothing was written")
            _fsync_tree(src)
            with _signals_held():
                self._install(src)
        except OSError as err:
            self.discard()
            raise self._error(err) from None
        self.discard()

    def _install(self, src: Path) -> None:
        t = self.target
        if self._stream:
            if src.is_dir():
                raise OutputError(f"cannot write {t}: a bag directory cannot go to a special file")
            with open(src, "rb") as fin, open(t, "wb") as fout:
                shutil.copyfileobj(fin, fout, 1 << 20)
            return
        exists = os.path.lexists(t)
        if exists and not self.overwrite:
            raise OutputError(f"{t} exists", errno.EEXIST)
        if exists and t.is_dir() and not t.is_symlink():
            ok, why = is_replaceable_bag(t) if self.bag else (False, "is a directory")
            if not ok:
                raise OutputError(f"{t} {why}; not replaced", errno.EISDIR)
            # Swap: the old bag aside, the new one in, then the old one deleted (put back if the rename fails).
            old = Path(tempfile.mkdtemp(prefix=f".{t.name}.", suffix=".old", dir=self.dir)) / "old"
            os.rename(t, old)
            try:
                os.rename(src, t)
            except BaseException:
                os.rename(old, t)
                raise
            return
        if src.is_dir() and exists:  # a bag directory replacing a file (a .mcap or a link)
            os.unlink(t)
        os.replace(src, t)


@contextlib.contextmanager
def atomic_open(path: PathLike, mode: str = "w", *, overwrite: bool = True, **kwargs: object) -> Iterator[IO]:
    """``open(path, mode)`` for writing, staged: the file appears at ``path`` only once it is complete."""
    if not any(c in mode for c in "wx"):
        raise ValueError(f"atomic_open writes a new file; mode {mode!r}")
    with Staged(path, overwrite=overwrite) as st:
        with open(st.path, mode.replace("x", "w"), **kwargs) as f:  # type: ignore[call-overload]
            yield f


def write_text(path: PathLike, text: str, *, encoding: str = "utf-8", overwrite: bool = True) -> None:
    """``Path(path).write_text(text)``, staged."""
    with atomic_open(path, "w", encoding=encoding, overwrite=overwrite) as f:
        f.write(text)


# ---------------------------------------------------------------------------------------------------------------
# Checking every output before the work starts
# ---------------------------------------------------------------------------------------------------------------
def _resolved(p: Path) -> Path:
    return Path(os.path.realpath(p))


def _same(a: Path, b: Path) -> bool:
    try:
        return _resolved(a) == _resolved(b) or (a.exists() and b.exists() and os.path.samefile(a, b))
    except OSError:
        return False


def _inside(inner: Path, outer: Path) -> bool:
    """``inner`` lies inside the directory ``outer`` (by resolved paths)."""
    return _resolved(outer) in _resolved(inner).parents


class OutputPlan:
    """The outputs of one command, checked together before the work starts (:meth:`check`).

    Args:
        force: ``--force`` was given: existing outputs may be replaced (files, and bags per
            :func:`is_replaceable_bag`).
        inputs: the files the command reads; no output may be one of them or lie inside one (a rosbag2
            directory), and no bag directory output may contain one — ``--force`` or not.
        force_option: how the command spells ``--force`` (named in the messages).
    """

    def __init__(self, force: bool = False, inputs: Iterable[Optional[PathLike]] = (),
                 force_option: str = "--force") -> None:
        self.force = force
        self.force_option = force_option
        self.inputs: list[tuple[Path, str]] = []
        self.outputs: list[tuple[Path, str, bool]] = []
        self._created: list[Path] = []
        self.existing: list[Path] = []
        for p in inputs:
            if p is not None:
                self.add_input(p)

    def add_input(self, path: PathLike, what: str = "input") -> None:
        self.inputs.append((Path(path), what))

    def add(self, path: Optional[PathLike], option: str, *, bag: bool = False) -> Optional[Path]:
        """Register an output (``option`` names it in messages, e.g. ``--tum``); None is skipped."""
        if path is None:
            return None
        p = Path(path)
        self.outputs.append((p, option, bag))
        return p

    def check(self, create_dirs: bool = False) -> None:
        """Raise :class:`OutputError` (one line naming the path and the option) for the first bad output.

        ``create_dirs``: a missing output directory is acceptable when its nearest existing ancestor is a
        writable directory (then :meth:`make_dirs` creates it).
        """
        seen: list[tuple[Path, str]] = []
        self.existing = [p for p, _, _ in self.outputs if os.path.lexists(p)]
        for path, option, bag in self.outputs:
            # an option is named with its value ("--tum t.txt"); a positional (OUT, OUTDIR) is the path alone
            label = f"{option} {path}" if option.startswith("-") else str(path)
            for other, other_option in seen:
                if _same(path, other):
                    raise OutputError(f"{label}: the same path as {other_option}; give each output its own path")
            seen.append((path, option))
            for inp, what in self.inputs:
                if _same(path, inp) or _inside(path, inp):
                    where = "is" if _same(path, inp) else "lies inside"
                    raise OutputError(f"{label} {where} the {what} {inp}; write the output elsewhere")
                dir_output = bag and path.suffix != ".mcap"
                if (dir_output or path.is_dir()) and _inside(inp, path):
                    raise OutputError(f"{label} would replace the directory holding the {what} {inp}; "
                                      "write the output elsewhere")
            self._check_location(path, label, create_dirs)
            if os.path.lexists(path) and not _is_stream(path):
                if not self.force:
                    raise OutputError(f"{label} exists (use {self.force_option} to overwrite it)", errno.EEXIST)
                if path.is_dir() and not path.is_symlink():
                    ok, why = is_replaceable_bag(path) if bag else (False, "is a directory")
                    if not ok:
                        raise OutputError(f"{label} {why}; not replaced, even with {self.force_option}",
                                          errno.EISDIR)
                elif bag:
                    ok, why = is_replaceable_bag(path)
                    if not ok and path.suffix != ".mcap":
                        raise OutputError(f"{label} {why}; not replaced, even with {self.force_option}")
            elif _is_stream(path) and bag:
                raise OutputError(f"{label} is a special file; a bag must go to a file or directory")
            elif _is_stream(path) and not self.force:
                raise OutputError(f"{label} exists (use {self.force_option} to write into it)", errno.EEXIST)

    def _check_location(self, path: Path, label: str, create_dirs: bool) -> None:
        parent = path.parent
        if create_dirs:
            while not parent.exists() and parent != parent.parent:
                parent = parent.parent
        if not parent.exists():
            raise OutputError(f"{label}: directory {parent} does not exist", errno.ENOENT)
        if not parent.is_dir():
            raise OutputError(f"{label}: {parent} is not a directory", errno.ENOTDIR)
        if _is_stream(path):
            return
        # effective ids: what the writes will run with (they differ from the real ids under setuid/seteuid)
        if not os.access(parent, os.W_OK | os.X_OK, effective_ids=os.access in os.supports_effective_ids):
            raise OutputError(f"{label}: directory {parent} is not writable", errno.EACCES)

    def make_dirs(self) -> None:
        """Create the missing output directories (after :meth:`check` with ``create_dirs``)."""
        for path, _, _ in self.outputs:
            missing = []
            d = path.parent
            while not d.exists() and d != d.parent:
                missing.append(d)
                d = d.parent
            for d in reversed(missing):
                d.mkdir()
                self._created.append(d)

    def remove_new_outputs(self) -> None:
        """After a failure: remove the outputs that did not exist at :meth:`check` (a command's outputs are then
        all or nothing), and the directories :meth:`make_dirs` created if empty."""
        for path, _, _ in self.outputs:
            if path in self.existing or not os.path.lexists(path) or _is_stream(path):
                continue
            if path.is_dir() and not path.is_symlink():
                shutil.rmtree(path, ignore_errors=True)
            else:
                with contextlib.suppress(OSError):
                    path.unlink()
        for d in reversed(self._created):
            with contextlib.suppress(OSError):
                d.rmdir()
        self._created.clear()
