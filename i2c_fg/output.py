"""Output directories of the command line (``i2c-fg solve``, ``study`` and ``mpc``), written as a whole.

Every file goes into a fresh hidden staging directory beside DIR, which replaces DIR only when complete. A
non-empty DIR is refused unless ``force`` (then it is replaced, old files and all); whether files can be
created there is probed before any work (:class:`OutputDir`). A bad target is a :class:`UsageError` (one
line, exit status 2, before any work); a write that fails after the work is an :class:`OutputError` (one
line, exit status 1) that says where the essentials were kept.
"""

from __future__ import annotations

import errno
import os
import secrets
import shutil
import signal
import tempfile
from pathlib import Path


class UsageError(Exception):
    """A bad command-line argument (reported in one line, exit status 2)."""


class OutputError(Exception):
    """Writing the outputs failed after the work was done (one line, exit status 1)."""


class OutputDir:
    """The target of ``--out``: checked before any work, then filled through a staging directory.

    The staging directory is created in the target's nearest existing ancestor (so the
    final rename stays on one file system) and renamed onto the target when every
    file is written; the swap runs with SIGINT blocked, so an interrupt lands before
    it (nothing changed) or after it (everything written).
    """

    def __init__(self, raw: str, force: bool) -> None:
        if raw.strip() == "":
            raise UsageError("--out must name a directory, got an empty string")
        self.target = Path(raw).expanduser().absolute()
        self.shown, self.force = raw, force
        cwd = Path.cwd().resolve()
        resolved = self.target.resolve()
        if resolved == cwd or resolved in cwd.parents:
            raise UsageError(f"--out {raw} is the current directory or one of its parents; name a new directory")
        if self.target.exists() and not self.target.is_dir():
            raise UsageError(f"--out {raw} exists and is not a directory")
        if self.target.is_dir() and any(self.target.iterdir()) and not force:
            raise UsageError(f"--out {raw} is not empty; use --force to replace it as a whole")
        self.ancestor = self.target.parent
        while not self.ancestor.exists():
            self.ancestor = self.ancestor.parent
        if not self.ancestor.is_dir():
            raise UsageError(f"--out {raw} cannot be created: {self.ancestor} is not a directory")
        probe = self._fresh(".i2c-fg-probe-")
        try:
            probe.mkdir()
            (probe / "probe").write_bytes(b"")
            (probe / "probe").unlink()
            probe.rmdir()
        except OSError as error:
            shutil.rmtree(probe, ignore_errors=True)
            raise UsageError(f"--out {raw} is not writable: cannot create files in {self.ancestor} "
                             f"({error.strerror or error})") from None

    def _fresh(self, prefix: str) -> Path:
        return self.ancestor / f"{prefix}{self.target.name}-{secrets.token_hex(4)}"

    def stage(self) -> Path:
        """A new empty staging directory (mode from the umask, like any new directory)."""
        staging = self._fresh(".i2c-fg-staging-")
        staging.mkdir()
        return staging

    def commit(self, staging: Path) -> list[str]:
        """Replace the target by ``staging``; return the names written."""
        names = sorted(p.name for p in staging.iterdir())
        previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            self.target.parent.mkdir(parents=True, exist_ok=True)
            if not self.force and self.target.is_dir() and any(self.target.iterdir()):  # filled since the check
                raise FileExistsError(errno.ENOTEMPTY, "it was filled while this run worked; not replaced without "
                                                       "--force")
            if self.target.exists():
                old = self._fresh(".i2c-fg-replaced-")
                os.rename(self.target, old)
                try:
                    os.rename(staging, self.target)
                except OSError:
                    os.rename(old, self.target)
                    raise
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.rename(staging, self.target)
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, previous)
        return names

    def write(self, fill, keep=None) -> list[str]:
        """Stage, ``fill(staging)``, commit. On failure the staging directory is removed; an OSError
        becomes an OutputError that says where ``keep(directory)`` (if given) saved the essentials."""
        staging = None
        try:
            staging = self.stage()
            fill(staging)
            names = self.commit(staging)
            staging = None
            return names
        except OSError as error:
            reason = f"could not write --out {self.shown} ({error.strerror or error})"
            raise OutputError(f"{reason}; {_keep(keep)}") from None
        finally:
            if staging is not None:
                shutil.rmtree(staging, ignore_errors=True)


def _keep(keep) -> str:
    """Save the essentials through ``keep(directory)`` in a new temporary directory; say where."""
    if keep is None:
        return "nothing was written"
    try:
        kept = Path(tempfile.mkdtemp(prefix="i2c-fg-result-"))
        keep(kept)
    except OSError as error:
        return f"the result could not be kept either ({error.strerror or error})"
    return f"the result ({', '.join(sorted(p.name for p in kept.iterdir()))}) is kept in {kept}"
