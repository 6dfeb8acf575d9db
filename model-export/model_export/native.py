"""The C++ half of the packed trunk (`csrc/packed_trunk.cpp`), compiled on first use and cached.

torch's own extension builder compiles it against the installed torch (its headers ship in the wheel) with the
machine's C++ compiler and ninja (a pinned dependency), into torch's extension cache (`$TORCH_EXTENSIONS_DIR`,
default `~/.cache/torch_extensions`); a changed source or torch rebuilds it, an unchanged one loads in well under
a second. `scripts/setup.sh` builds it once so that neither training nor the tests wait ~1 min for the compiler.
Learner processes load the same cached build (torch's builder holds a lock while it compiles).
"""

from __future__ import annotations

import functools
import os
from pathlib import Path
from types import ModuleType

SOURCE = Path(__file__).with_name("csrc") / "packed_trunk.cpp"
MODULE_NAME = "model_export_packed_trunk"


class NativeBuildError(RuntimeError):
    """The C++ part could not be compiled or loaded; the message carries the compiler's output."""


@functools.cache
def packed_trunk() -> ModuleType:
    """The compiled module (`trunk_forward`, `trunk_backward`, `csr_product`)."""
    from torch.utils import cpp_extension

    try:
        import ninja
    except ImportError as error:
        raise NativeBuildError(f"building {SOURCE} needs the pinned ninja package (scripts/setup.sh installs it): "
                               f"{error}") from error
    # torch's builder runs `ninja` from PATH; the pinned one sits in the venv, which may not be on PATH.
    if ninja.BIN_DIR not in os.environ.get("PATH", "").split(os.pathsep):
        os.environ["PATH"] = ninja.BIN_DIR + os.pathsep + os.environ.get("PATH", "")
    try:
        return cpp_extension.load(name=MODULE_NAME, sources=[str(SOURCE)], extra_cflags=["-O3"], verbose=False)
    except (RuntimeError, OSError, ImportError) as error:
        raise NativeBuildError(f"building {SOURCE} failed (needs a C++ compiler, g++ or clang++): {error}") from error


def main() -> None:
    """Build (or find) the module and say where it is (scripts/setup.sh; `python -m` would import this module
    twice, since the package's `__init__` already imports it through the networks)."""
    module = packed_trunk()
    print(f"{MODULE_NAME}: {module.__file__}")
