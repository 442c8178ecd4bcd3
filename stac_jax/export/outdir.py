"""The atomic output folder: results are written into `.NAME.partial` next to `NAME` and renamed on success.

A run that fails with an error removes the partial folder (and any parent folders it created), so nothing is
left; an interrupted or killed run keeps it, with a session checkpoint, for `--resume`. `--force` replaces old
results whole (the old folder is moved aside and deleted only after the new one is in place).
"""
from __future__ import annotations

import os
import shutil


class OutputError(ValueError):
    """The output path cannot be used as asked."""


class OutputDir:
    def __init__(self, out, *, force: bool = False, resume: bool = False):
        self.out = os.path.abspath(os.fspath(out))
        parent, name = os.path.split(self.out)
        self.partial = os.path.join(parent, f".{name}.partial")
        self.force, self.resume = force, resume
        self._created: list[str] = []

    def check(self) -> None:
        """Refuse an unusable `--out` before any work (nothing is created here)."""
        out = self.out
        if os.path.exists(out) and not os.path.isdir(out):
            raise OutputError(f"--out {out} is an existing file, not a folder; give a folder path")
        if os.path.isdir(out) and os.listdir(out) and not self.force:
            raise OutputError(f"--out {out} is not empty; pass --force to replace its contents")
        if self.resume and not os.path.isdir(self.partial):
            raise OutputError(f"--resume: no interrupted run of {out} to continue (no {self.partial})")
        if os.path.isdir(self.partial) and not (self.resume or self.force):
            raise OutputError(f"an interrupted run of {out} left {self.partial}; pass --resume to continue it "
                              "or --force to start again")
        parent = _existing_parent(out)
        if not os.path.isdir(parent):
            raise OutputError(f"--out {out}: {parent} is a file, not a folder")
        if not os.access(parent, os.W_OK):
            raise OutputError(f"--out {out}: cannot write in {parent}")

    def protect(self, paths) -> None:
        """Refuse an `--out` that holds (or is) one of `paths` (the inputs, the checkpoint, the working or home
        folder): replacing it with --force, or removing a failed run, must never delete what the user gave."""
        out = os.path.realpath(self.out)
        for path in paths:
            real = os.path.realpath(os.fspath(path))
            if os.path.commonpath([real, out]) == out:
                raise OutputError(f"--out {self.out} contains {path}, which this run reads or runs in; choose "
                                  "an output folder of its own")

    def begin(self) -> str:
        """Create (or, resuming, reuse) the partial folder; returns its path."""
        parent = os.path.dirname(self.out)
        missing = []
        while not os.path.exists(parent):
            missing.append(parent)
            parent = os.path.dirname(parent)
        for d in reversed(missing):
            os.mkdir(d)
            self._created.append(d)
        if self.resume:
            return self.partial
        shutil.rmtree(self.partial, ignore_errors=True)  # --force: an old interrupted run
        os.mkdir(self.partial)
        return self.partial

    def commit(self) -> None:
        """Move the finished results into place (replacing old ones under --force)."""
        old = None
        if os.path.exists(self.out):
            old = f"{self.partial}.old"
            shutil.rmtree(old, ignore_errors=True)
            os.rename(self.out, old)
        try:
            os.rename(self.partial, self.out)
        except OSError:
            if old:
                os.rename(old, self.out)  # the old results go back where they were
            raise
        if old:
            shutil.rmtree(old)

    def abort(self) -> None:
        """Remove everything this run created."""
        shutil.rmtree(self.partial, ignore_errors=True)
        for d in reversed(self._created):
            try:
                os.rmdir(d)
            except OSError:
                pass


def _existing_parent(path: str) -> str:
    parent = os.path.dirname(path)
    while not os.path.exists(parent):
        parent = os.path.dirname(parent)
    return parent
