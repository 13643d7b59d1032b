"""One Triton kernel file of ``kernels/`` as a module, imported on first use, for the ops that
launch it (``correlation``, ``pointwise_net``; the window-attention kernels keep a private
interpreted copy and load themselves, ``costformer/ops/window_attention.py``).

The installed package has the kernels as ``costformer._kernels.<name>``; a source checkout has
them in ``kernels/<name>.py``, imported under the same names (:func:`kernel_package`). Triton reads ``TRITON_INTERPRET`` when a ``@triton.jit`` function
is defined, so the module records the mode it was imported in and :meth:`TritonKernels.reason`
refuses tensors of the other device type.
"""
from __future__ import annotations

import importlib
import importlib.util
import os
import sys
from pathlib import Path
from typing import Optional

_REPO_ROOT = Path(__file__).resolve().parents[2]


def kernel_package():
    """``costformer._kernels``: the installed package, or in a source checkout (``PYTHONPATH``, no
    install) ``kernels/`` registered under that name, so that its modules import as
    ``costformer._kernels.<name>`` and import each other (``kernels/launch.py``) relatively."""
    name = "costformer._kernels"
    if name in sys.modules:
        return sys.modules[name]
    try:
        return importlib.import_module(name)
    except ImportError:
        init = _REPO_ROOT / "kernels" / "__init__.py"
        if not init.is_file():
            raise
        spec = importlib.util.spec_from_file_location(name, init, submodule_search_locations=[str(init.parent)])
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
        return module


class TritonKernels:
    """``kernels/<name>.py``: :meth:`module` (None when Triton cannot be imported, :attr:`error`
    says why) and :meth:`reason` (why it cannot run on CPU / CUDA tensors, or None)."""

    def __init__(self, name: str, what: str = "Triton kernels"):
        self.name, self.what = name, what
        self.qualified = f"costformer._kernels.{name}"
        self._module = None
        self._loaded = False
        self.interpret = False
        self.error: Optional[str] = None

    def _load(self):
        kernel_package()
        return importlib.import_module(self.qualified)

    def module(self):
        """The kernel module, imported on first use (None: Triton is unavailable)."""
        if not self._loaded:
            self._loaded = True
            self.interpret = os.environ.get("TRITON_INTERPRET", "0") == "1"
            try:
                self._module = self._load()
            except Exception as exc:  # no triton, broken install
                self._module = None
                self.error = f"Triton is unavailable ({type(exc).__name__}: {exc})"
        return self._module

    def reason(self, on_cuda: bool) -> Optional[str]:
        """Why the kernels cannot run on CUDA (``on_cuda``) or CPU tensors; None: they can."""
        if not on_cuda and os.environ.get("TRITON_INTERPRET", "0") != "1":
            return f"CPU tensors run the {self.what} only under TRITON_INTERPRET=1"
        if self.module() is None:
            return self.error
        if self.interpret != (not on_cuda):
            mode = "interpreter" if self.interpret else "GPU"
            return f"the {self.what} were imported in {mode} mode (TRITON_INTERPRET is read at first import)"
        return None
