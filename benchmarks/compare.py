"""The method comparison (policies.compare): every trained method and seed and the classic controllers
on the same worlds and evaluation seeds; JSON, PNGs, a markdown table and the paper's claims.

    .venv/bin/python benchmarks/compare.py --methods acmasac,cmasac,amasac,masac,maddpg,rrtstar,apf \
        --worlds world1,world2,world3,world4,world5 --episodes 100 --runs runs/compare --out results/compare

The run-folder layout it reads is in docs/methods.md."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from policies.compare import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
