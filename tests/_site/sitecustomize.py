"""Put on PYTHONPATH by tests/conftest.py for every process a test starts: with HELIX_LOOPWATCH_FILE set, the
process's asyncio loops are watched for slow callbacks (tests/loopwatch.py), each written to that file."""
import os
import sys

_path = os.environ.get("HELIX_LOOPWATCH_FILE")
if _path:
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    try:
        import loopwatch
        loopwatch.install_to_file(_path)
    finally:
        del sys.path[0]

# a sitecustomize further along sys.path (a distribution's own) still runs
_here = os.path.dirname(os.path.abspath(__file__))
for _d in sys.path:
    _f = os.path.join(_d or ".", "sitecustomize.py")
    if os.path.abspath(_d or ".") != _here and os.path.isfile(_f):
        with open(_f) as _fh:
            exec(compile(_fh.read(), _f, "exec"), {"__name__": "sitecustomize", "__file__": _f})
        break
