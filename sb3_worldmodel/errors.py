"""Errors a user can fix. The CLI prints them as one line on stderr and exits with code 2."""


class UserError(Exception):
    """Bad input from the user: a path, a file or a flag value. The message names the thing and the problem."""


class CheckpointError(UserError, ValueError):
    """A checkpoint file that is missing, foreign, truncated, too new or does not match its config."""


class NonFiniteLossError(UserError, FloatingPointError):
    """Training met a NaN or infinite loss and stopped; the message names the epoch and batch."""


class Terminated(KeyboardInterrupt):
    """
    The process received SIGTERM (``kill``, a scheduler preempting the job): it unwinds as an interrupted run, so
    the files record "interrupted" and the same command resumes (``parallel.lifetime.sigterm_as_interrupt``).
    """
