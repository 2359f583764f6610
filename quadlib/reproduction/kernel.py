"""The Jupyter kernel the notebooks run on: ``quadlib``, registered inside the environment that has quadlib.

The notebooks name this kernel in their metadata; JupyterLab (``make lab``) and the pipeline (papermill) both
resolve it.  It is registered with ``--sys-prefix`` semantics (``<venv>/share/jupyter/kernels/quadlib``) so it
always runs the interpreter of the environment that installed it, and its environment sets matplotlib's inline
backend: figures are displayed in the notebook even when the caller exports ``MPLBACKEND=Agg``.

The pipeline's kernels talk over IPC sockets (no TCP port, nothing another machine could reach), and what a
kernel writes to its own standard error (ipykernel's log: start-up notices, the interrupt jupyter_client sends
before every shutdown) goes to a log file beside the report instead of the terminal.
"""
from __future__ import annotations

import json
import logging
import shutil
import sys
import tempfile
from pathlib import Path

from jupyter_client import AsyncKernelManager
from jupyter_client.kernelspec import KernelSpecManager, NoSuchKernel
from traitlets import CaselessStrEnum, default

logger = logging.getLogger(__name__)

KERNEL_NAME = "quadlib"
DISPLAY_NAME = "Python 3 (quadlib)"
#: matplotlib's inline backend: every figure a cell leaves open is displayed (and closed) after the cell.
INLINE_BACKEND = "module://matplotlib_inline.backend_inline"
KERNEL_ENV = {"MPLBACKEND": INLINE_BACKEND}


def kernels_dir(prefix: str | Path | None = None) -> Path:
    """``<prefix>/share/jupyter/kernels`` of the environment (default: the running interpreter's)."""
    return Path(prefix if prefix is not None else sys.prefix) / "share" / "jupyter" / "kernels"


def register_kernel(prefix: str | Path | None = None) -> Path:
    """Register (or refresh) the ``quadlib`` kernel in ``prefix`` (default ``sys.prefix``); return its folder."""
    from ipykernel.kernelspec import install

    folder = install(kernel_name=KERNEL_NAME, display_name=DISPLAY_NAME, prefix=str(prefix or sys.prefix),
                     env=dict(KERNEL_ENV))
    logger.info("registered kernel %r in %s", KERNEL_NAME, folder)
    return Path(folder)


def _is_current(spec_file: Path) -> bool:
    """Whether ``kernel.json`` runs this interpreter with the inline backend."""
    try:
        spec = json.loads(spec_file.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    argv = spec.get("argv") or [""]
    return Path(argv[0]) == Path(sys.executable) and spec.get("env", {}) == KERNEL_ENV


def ensure_kernel() -> Path:
    """The venv's ``quadlib`` kernel folder, registered first if it is missing or points elsewhere.

    Raises ``RuntimeError`` outside a virtual environment (the kernel is never written into a system
    Python; run ``make venv``).
    """
    folder = kernels_dir() / KERNEL_NAME
    if _is_current(folder / "kernel.json"):
        return folder
    if sys.prefix == sys.base_prefix:
        raise RuntimeError(f"the {KERNEL_NAME!r} kernel is not registered in {sys.prefix} and this is not a "
                           f"virtual environment; run `make venv` and use .venv/bin/python")
    return register_kernel()


class VenvKernelSpecManager(KernelSpecManager):
    """Kernel specs of the running environment only: a ``quadlib`` kernel in the user's Jupyter folder (which
    Jupyter would otherwise prefer) can never shadow the venv's."""

    @default("kernel_dirs")
    def _venv_kernel_dirs(self) -> list[str]:
        return [str(kernels_dir())]


class PipelineKernelManager(AsyncKernelManager):
    """The kernel manager papermill's client uses: the venv's kernel spec, IPC sockets in a private folder,
    the kernel's standard error appended to ``log_path`` (set per notebook: nbclient instantiates the class).
    """

    log_path: Path | None = None
    transport = CaselessStrEnum(["tcp", "ipc"], default_value="ipc", config=True)

    @default("kernel_spec_manager")
    def _venv_kernel_spec_manager(self) -> KernelSpecManager:
        return VenvKernelSpecManager(parent=self)

    async def _async_pre_start_kernel(self, **kw):
        if self.kernel_name != KERNEL_NAME:
            raise NoSuchKernel(self.kernel_name)
        if getattr(self, "_socket_dir", None) is None:  # a restart keeps the folder and the log file
            self._socket_dir = tempfile.mkdtemp(prefix="quadlib-kernel-")  # 0700: the sockets are ours alone
            self.ip = str(Path(self._socket_dir) / "kernel")
        if self.log_path is not None and getattr(self, "_log_file", None) is None:
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
            self._log_file = open(self.log_path, "ab")  # noqa: SIM115 (closed in _async_cleanup_resources)
            kw["stderr"] = self._log_file
        return await super()._async_pre_start_kernel(**kw)

    async def _async_cleanup_resources(self, restart: bool = False) -> None:
        await super()._async_cleanup_resources(restart=restart)
        if restart:
            return
        log_file = getattr(self, "_log_file", None)
        if log_file is not None:
            log_file.close()
            self._log_file = None
        socket_dir = getattr(self, "_socket_dir", None)
        if socket_dir is not None:
            shutil.rmtree(socket_dir, ignore_errors=True)
            self._socket_dir = None


def pipeline_kernel_manager(log_path: Path) -> type[PipelineKernelManager]:
    """A :class:`PipelineKernelManager` subclass whose kernels append their standard error to ``log_path``."""
    return type("NotebookKernelManager", (PipelineKernelManager,), {"log_path": Path(log_path)})
