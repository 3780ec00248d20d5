"""Load the repository root as the package ``pvrt`` (for the CLI, benchmarks and tools)."""

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def load():
    if "pvrt" in sys.modules:
        return sys.modules["pvrt"]
    spec = importlib.util.spec_from_file_location(
        "pvrt", ROOT / "__init__.py", submodule_search_locations=[str(ROOT)])
    module = importlib.util.module_from_spec(spec)
    sys.modules["pvrt"] = module
    spec.loader.exec_module(module)
    return module
