"""CI, beside mypy: warm what every test process would otherwise compile for itself.

Python writes the bytecode of the modules imported here (run with PYTHONDONTWRITEBYTECODE unset), and numba
caches the simulator's kernels (ORCA, the step, the social force) on their first call. Without it, each test
process compiled what it imported, and both test workers compiled the kernels at once.
"""

import tempfile

import gymnasium  # noqa: F401
import imageio_ffmpeg  # noqa: F401
import matplotlib.pyplot  # noqa: F401
import minari  # noqa: F401
import nflows  # noqa: F401
import ray  # noqa: F401
import rerun  # noqa: F401
import sklearn.manifold  # noqa: F401
import tensorboard  # noqa: F401
import torch  # noqa: F401

import crowdlens.data.export  # noqa: F401
import crowdlens.experiments.pipeline  # noqa: F401
import crowdlens.experiments.ray_backend  # noqa: F401
import crowdlens.gym  # noqa: F401
import crowdlens.report.build  # noqa: F401
import crowdlens.train.cql  # noqa: F401
import crowdlens.train.flow  # noqa: F401
import crowdlens.train.ldm  # noqa: F401
from crowdlens.cli import app

with tempfile.TemporaryDirectory() as tmp:
    app(["simulate", "--episodes", "2", "--policy", "orca"], standalone_mode=False)
    app(["evaluate", "--method", "force", "--episodes", "2", "--out", f"{tmp}/force"], standalone_mode=False)
