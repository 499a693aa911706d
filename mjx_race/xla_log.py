"""Keeps XLA's false alarm on loading a cached CPU program out of a command's stderr.

The cause (jaxlib 0.9.2): on a CPU with AVX-512, XLA adds the LLVM *tuning* features
`+prefer-no-gather` and `+prefer-no-scatter` to the target of every program it compiles
(xla/backends/cpu/target_machine_options.cc, EnableFeaturesIfAVX512). When a program is loaded
back from the persistent compilation cache, cpu_aot_loader.cc checks each `+` feature it was
compiled with against the host's ISA features, which never list tuning features, and logs, per
feature and per program, an ERROR ending "This could lead to execution errors such as SIGILL" -
then loads the program and runs it (a cache hit). A tuning feature only steers the choice among
instructions the CPU has, so the alarm is false; later XLA skips `prefer-`/`fast-` features in
that check. No flag makes the two lists agree short of `--xla_cpu_max_isa=AVX2`, which would give
up AVX-512 code (and re-key the cache) to silence a log line, and TF_CPP_MIN_LOG_LEVEL=3 would
hide every error. So the command lines drop exactly these lines, as that later XLA does: a real
mismatch (a cache copied from a CPU without, say, `+avx512f`) still prints.

The filter is for entry points (`python -m sweep`, `python -m mjx_race.render`), not for a
library import: it takes over the process's file descriptor 2. Run as a script, this file is the
filter itself (standard library only, so that it starts in milliseconds).
"""

from __future__ import annotations

import atexit
import io
import os
import re
import subprocess
import sys

# The loader's line for one tuning feature (`prefer-...`, `fast-...`), as the later XLA skips them.
FALSE_ALARM = re.compile(rb"Loading XLA:CPU AOT result\. Target machine feature \+(?:prefer|fast)-[\w-]+ is not ")
DRAIN_TIMEOUT_S = 2.0  # at exit, how long the filter may take to pass on the last lines

_installed = False


def drop_cache_false_alarms() -> None:
    """Routes native code's stderr (fd 2, where XLA logs) through a filter process that drops
    FALSE_ALARM lines; once per process, on POSIX, before the first cached program loads.

    A child process rather than a thread: it drains the pipe to its end even after this process
    dies, so a native crash's last message still prints. Python's sys.stderr is pointed straight
    at the original stream, so tracebacks, warnings and progress bars (which redraw mid-line, and a
    line filter would hold them back) keep their order and speed.
    """
    global _installed
    if _installed or os.name != "posix" or not _is_open(2):
        return
    original = os.dup(2)
    read_end, write_end = os.pipe()
    process = subprocess.Popen(
        [sys.executable, "-I", "-S", os.path.abspath(__file__)], stdin=read_end, stdout=original, start_new_session=True
    )  # Ctrl-C stops us, not it
    os.close(read_end)
    if sys.stderr is not None:
        sys.stderr.flush()
        sys.stderr = _text_stream(original, sys.stderr)
    os.dup2(write_end, 2)
    os.close(write_end)
    atexit.register(_drain, process, original)
    _installed = True


def _is_open(fd: int) -> bool:
    try:
        os.fstat(fd)
        return True
    except OSError:
        return False


def _text_stream(fd: int, like) -> io.TextIOWrapper:
    """An unbuffered text stream on `fd` with `like`'s encoding, as Python's own stderr is."""
    return io.TextIOWrapper(
        io.FileIO(fd, "w", closefd=False), encoding=like.encoding, errors=like.errors, line_buffering=True, write_through=True
    )


def _drain(process: subprocess.Popen, original: int) -> None:
    """At exit, hands fd 2 back and lets the filter finish, so that no line of ours prints after
    the shell's next prompt."""
    os.dup2(original, 2)  # closes our end of the pipe: the filter reads on to its end, then exits
    try:
        process.wait(DRAIN_TIMEOUT_S)
    except subprocess.TimeoutExpired:  # a child process of ours still holds the pipe
        pass


def _filter() -> None:
    source, sink = sys.stdin.buffer, sys.stdout.buffer
    for line in source:  # a line as soon as it is complete; a last partial one at the end
        if FALSE_ALARM.search(line):
            continue
        try:
            sink.write(line)
            sink.flush()
        except BrokenPipeError:  # the reader left (`| head`): drain on into /dev/null, so that
            os.dup2(os.open(os.devnull, os.O_WRONLY), sink.fileno())  # writers never block


if __name__ == "__main__":
    _filter()
