"""The README's Python quickstart runs as written and prints what it computes."""
import contextlib
import io
import pathlib
import re

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def test_quickstart_runs_as_written():
    text = README.read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    quick = next(b for b in blocks if "solve_dare_certified" in b and "make_controller" in b)
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        exec(compile(quick, "README.md quickstart", "exec"), {"__name__": "__readme__"})
    out = buf.getvalue()
    assert "DARE: certified True" in out and "rho(A - BK)" in out
    for name in ("sdre", "mpnc"):
        line = next(ln for ln in out.splitlines() if ln.startswith(f"{name}: cost "))
        assert "crashed False" in line
