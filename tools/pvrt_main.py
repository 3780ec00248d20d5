"""Entry point of ./pvrt: run the CLI with the repository loaded as ``pvrt``."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import load_pvrt  # noqa: E402

# Guarded: worker processes spawned by multiprocessing (Dask's local cluster) re-run this
# file as __mp_main__ and must not run the CLI again.
if __name__ == "__main__":
    load_pvrt.load()
    from pvrt.addon import cli, compat  # noqa: E402

    try:
        code = cli.main(sys.argv[1:])
    except SystemExit as exc:       # argparse's usage errors
        if isinstance(exc.code, str):
            print(exc.code, file=sys.stderr)
        code = exc.code if isinstance(exc.code, int) else int(exc.code is not None)
    except BaseException:           # noqa: BLE001 - a traceback, then the same exit path
        import traceback

        traceback.print_exc()
        code = 1
    compat.exit_process(code)
