"""What the 2-rank torchrun tests launch: `vampo.cli.main(argv)`, optionally killed mid-checkpoint.

With VAMPO_TEST_KILL_STEP=N, rank 0 dies by `os._exit(137)` (no cleanup, as a SIGKILL would leave it) after the
first file of step N's checkpoint is written; torchrun then stops the other rank.
"""

from __future__ import annotations

import os
import sys

from vampo.train import checkpoint as ckpt

_KILL = os.environ.get("VAMPO_TEST_KILL_STEP")
if _KILL:
    _real, _files = ckpt.save_file, [0]

    def _save(tensors, path):  # noqa: ANN001 — the signature of safetensors' save_file
        if f".tmp_step_{int(_KILL):08d}" in str(path):
            _files[0] += 1
            if _files[0] == 2:
                os._exit(137)
        _real(tensors, path)

    ckpt.save_file = _save

if __name__ == "__main__":
    from vampo.cli import main

    sys.exit(main(sys.argv[1:]))
