"""Build step that pyproject.toml cannot express: copy the repository's `configs/` and
`proto/` (their one source) into the wheel as package data of decadqn_core, where
decadqn_core/shipped.py finds them. An editable install reads the source tree instead."""
from pathlib import Path
import shutil

from setuptools import setup
from setuptools.command.build_py import build_py

from_repo = Path(__file__).resolve().parent
SHIPPED = {"configs": ("*.yaml",), "proto": ("*.proto",)}


class BuildPyWithShipped(build_py):
    def run(self):
        super().run()
        if getattr(self, "editable_mode", False):
            return
        for name, patterns in SHIPPED.items():
            src = from_repo / name
            dest = Path(self.build_lib) / "decadqn_core" / "_shipped" / name
            shutil.rmtree(dest, ignore_errors=True)
            for pattern in patterns:
                for path in src.rglob(pattern):
                    target = dest / path.relative_to(src)
                    target.parent.mkdir(parents=True, exist_ok=True)
                    shutil.copy2(path, target)


setup(cmdclass={"build_py": BuildPyWithShipped})
