"""Exceptions raised by granular.

Every error a user can cause derives from :class:`GranularError`. Bad input is a
:class:`InputError`, which is also a :class:`ValueError`, so ``except ValueError``
keeps working in scripts that do not know our types.
"""

import errno


class GranularError(Exception):
    """Base class of all errors raised by granular."""


class InputError(GranularError, ValueError):
    """An argument or a file is not acceptable; raised before any work starts."""


class PackingError(InputError):
    """A packing is not a valid set of discs in a box (names the disc at fault)."""


class FileFormatError(InputError):
    """An HDF5 file is missing, truncated, foreign, or of an unknown schema."""


class FileWriteError(GranularError, OSError):
    """A file could not be written (a full disk, a file-size limit); names the file.

    Made as ``FileWriteError(errno, message)``: ``errno`` is the system's error number,
    and the text is the message alone."""

    def __str__(self) -> str:
        return str(self.strerror)


class FileInUseError(GranularError, OSError):
    """Another process holds the claim on a file that this one would write
    (:mod:`granular.io.claim`); names the file and, where it can, that process.

    ``path`` is the file, ``holder`` what the holder recorded (``pid``, ``host``,
    ``since``, ``command``; empty if unknown)."""

    def __init__(self, path: object, holder: dict | None = None):
        holder = dict(holder or {})
        who = "another process"
        if holder.get("pid") is not None:
            who += f" (pid {holder['pid']} on {holder.get('host', '?')}, since " \
                   f"{holder.get('since', '?')})"
        super().__init__(errno.EWOULDBLOCK, f"{path} is being written by {who}: wait for "
                         "it to end, or stop it (it resumes from its checkpoint), then run again")
        self.path, self.holder = path, holder

    def __str__(self) -> str:
        return str(self.strerror)


class PreparationError(GranularError, RuntimeError):
    """Sample preparation could not reach an isostatic rigid equilibrium."""


class ConvergenceError(GranularError, RuntimeError):
    """An iterative solver stopped before meeting its tolerance."""


class SampleFailedError(ConvergenceError):
    """The sample failed: one rearrangement moved a wall by more than the environment's
    ``failure_strain``, where the staircase of a loading test turns into unbounded strain.
    The message names the q at which it happened."""


class StopRequested(Exception):
    """A stop request reached a driver inside one step, or inside its reset, at a point
    where the step cannot be checkpointed (MD's relaxation, between two batches of MD
    steps: :attr:`granular.drivers.base.Driver.should_stop`). The driver has abandoned
    the step as a whole: its state is the one the step started from (after a reset
    stopped this way there is none, and the environment needs a reset).

    Not a :class:`GranularError`: nothing went wrong, and ``except GranularError`` must
    not take it for a failure. :meth:`granular.env.BiaxialEnv.run_to` and
    :func:`granular.run.run_one` end the run on it as on any stop (docs/stepping.md,
    "Stopping on request")."""
