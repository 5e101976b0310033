"""The CLI's filter of known third-party noise: C-level and Python output, live, real lines kept."""

import subprocess
import sys
import textwrap

from fper_jax import quiet

SCRIPT = textwrap.dedent(
    """
    import os, sys
    from fper_jax import quiet
    with quiet.known_noise():
        print("Failed to import warp: No module named 'warp'")
        print("Failed to import mujoco_warp: No module named 'warp'")
        os.write(1, b"WARNING: compiler attribute 'settotalmass' is deprecated and will go\\n\\n")
        print("a real line", flush=True)
        os.write(2, b"E1216 slow_operation_alarm.cc:73] \\n" + b"*" * 32 + b"\\n")
        os.write(2, b"[Compiling module jit_f] Very slow compile? If you want to file a bug, "
                    b"run with envvar XLA_FLAGS=--xla_dump_to=/tmp/foo and attach the results.\\n")
        os.write(2, b"*" * 32 + b"\\nWARNING: a real warning\\n")
    print("after")
    """
)


def test_known_noise_is_dropped_and_everything_else_kept():
    done = subprocess.run(
        [sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=60, check=True
    )
    assert done.stdout == "a real line\nafter\n"
    assert done.stderr == "WARNING: a real warning\n"


def test_filter_noise_keeps_unknown_lines():
    text = "Failed to import warp: No module named 'warp'\n\nkept\n\nalso kept\n"
    assert quiet.filter_noise(text) == "kept\n\nalso kept\n"
    assert not quiet.is_noise("Failed to import jax")
