"""Compile CasADi SX functions to C once and load them back (about 3x faster than CasADi's VM).

The generated source is hashed; the shared library is kept under ``$RACELLM_CACHE_DIR`` (default
``~/.cache/racellm_env``) so each function compiles once per machine (10-15 s for the MPC's QP builder).
Set ``RACELLM_COMPILE=0`` to use CasADi's virtual machine instead. Without a C compiler, or if
compilation fails, the uncompiled function is used and a warning says why: results are the same, only
slower.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import casadi as ca

FLAGS = ("-O2", "-shared", "-fPIC")


def cache_dir() -> Path:
    """Where compiled functions are kept."""
    return Path(os.environ.get("RACELLM_CACHE_DIR", Path.home() / ".cache" / "racellm_env"))


def compiled(function: ca.Function) -> ca.Function:
    """``function`` as compiled C, or ``function`` itself if compiling is off or impossible."""
    if os.environ.get("RACELLM_COMPILE", "1") == "0":
        return function
    compiler = shutil.which(os.environ.get("CC", "gcc"))
    if compiler is None:
        warnings.warn("no C compiler found: the MPC runs in CasADi's virtual machine (slower)", stacklevel=2)
        return function
    generator = ca.CodeGenerator(f"{function.name()}.c")
    generator.add(function)
    source = generator.dump()
    digest = hashlib.sha256((source + " ".join(FLAGS)).encode()).hexdigest()[:16]
    library = cache_dir() / f"{function.name()}-{digest}.so"
    if not library.is_file():
        library.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=library.parent) as scratch:
            c_file, built = Path(scratch) / f"{function.name()}.c", Path(scratch) / "built.so"
            c_file.write_text(source)
            result = subprocess.run(
                [compiler, *FLAGS, "-o", str(built), str(c_file), "-lm"], capture_output=True, text=True
            )
            if result.returncode != 0:
                warnings.warn(
                    f"compiling {function.name()} failed, using CasADi's VM: {result.stderr[-500:]}",
                    stacklevel=2,
                )
                return function
            os.replace(built, library)  # atomic: concurrent processes never load a half-written file
    return ca.external(function.name(), str(library))
