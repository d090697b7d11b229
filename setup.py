"""Build hook only (the metadata is in pyproject.toml): installs ``crowdlens-gymnasium.pth``.

The .pth file makes ``gymnasium.make("crowdlens/CrowdNav-v0")`` work with no crowdlens import
(``crowdlens_gymnasium_hook.py`` says how). setuptools has no declarative way to put a file at the
root of site-packages, so ``build_py`` writes it: into the wheel's root for ``pip install .``, and
into the editable wheel for ``pip install -e .``; ``pip uninstall`` removes it with the rest.
"""

import os

from setuptools import setup
from setuptools.command.build_py import build_py

PTH_NAME = "crowdlens-gymnasium.pth"
PTH_LINE = "import crowdlens_gymnasium_hook; crowdlens_gymnasium_hook.install()\n"


class BuildPyWithGymnasiumHook(build_py):
    def run(self) -> None:
        super().run()
        # An editable build writes non-package files straight into the unpacked wheel (install_lib).
        root = self.get_finalized_command("install").install_lib if self.editable_mode else self.build_lib
        os.makedirs(root, exist_ok=True)
        with open(os.path.join(root, PTH_NAME), "w", encoding="utf-8") as pth:
            pth.write(PTH_LINE)


setup(cmdclass={"build_py": BuildPyWithGymnasiumHook})
