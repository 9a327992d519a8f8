"""Starting a vtfset process from a test as a user's shell would."""

import signal


def as_from_a_shell() -> None:
    """A child starts with Ctrl-C's default disposition, as from a terminal: an ignored SIGINT is
    inherited through exec, and a process that starts with it ignored keeps ignoring it (as a
    background job does). Something earlier in a full test session leaves pytest's SIGINT ignored,
    which would make a Ctrl-C test's child deaf to it."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
