"""A reader that closes the pipe early (``unicycle --help | head -1``) ends the command
quietly: no BrokenPipeError traceback."""

import subprocess
import sys
from pathlib import Path

UNICYCLE = Path(sys.executable).with_name("unicycle")


def test_a_closed_pipe_ends_the_command_quietly():
    proc = subprocess.Popen([str(UNICYCLE), "--help"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    proc.stdout.close()  # the reader is gone before the command prints (it starts in ~1 s)
    with proc.stderr:
        err = proc.stderr.read().decode()
    proc.wait(timeout=120)
    assert "Traceback" not in err and "BrokenPipeError" not in err, err
    assert proc.returncode == 141
