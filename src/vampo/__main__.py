"""`python -m vampo` is the same CLI as `vampo` (and works under `torchrun -m vampo`)."""

from vampo.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
