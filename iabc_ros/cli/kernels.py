"""``iabc build-kernels``: compile the kernels ahead of time (:mod:`iabc_ros.app.kernels`), so
that ``iabc compensate``, ``iabc verify`` and the nodes start without Numba's JIT (~1 s of
CPU less per process). ``--check`` says whether this source's library is built."""

from __future__ import annotations

import argparse
import json
import sys

from ..core.errors import IabcError

__all__ = ["cmd_build_kernels"]


class KernelBuildError(IabcError):
    """The kernel library cannot be built here."""


def cmd_build_kernels(args: argparse.Namespace, progress) -> int:
    from ..app import kernels as aot

    if args.check:
        st = aot.library_status()
        print(json.dumps(st, indent=1) if args.json else
              f"{'built' if st['built'] else 'not built'}: {st['path']}"
              + (" (ignored: IABC_NO_AOT or IABC_NO_JIT is set)" if st["disabled"] else ""))
        return 0 if st["built"] else 1
    try:
        path = aot.build_library(force=args.force, verbose=args.verbose,
                                 progress=lambda s: progress("kernels", None, s))
    except RuntimeError as e:
        raise KernelBuildError(f"cannot build the kernels ahead of time: {e}") from None
    except Exception as e:      # pycc / the C compiler: one line, the JIT still serves
        raise KernelBuildError(f"cannot build the kernels ahead of time "
                               f"({type(e).__name__}: {str(e).strip().splitlines()[-1:]}); "
                               f"Numba's JIT is used instead") from None
    print(path, file=sys.stdout)
    return 0
