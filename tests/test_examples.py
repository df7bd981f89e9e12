"""The examples run as a user would run them."""
import importlib.util
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def _load(name):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_build_by_hand(tmp_path, capsys):
    out = tmp_path / "example.png"
    _load("build_by_hand").main(["--duration", "60", "--out", str(out)])
    assert out.stat().st_size > 1000
    text = capsys.readouterr().out
    n = int(text.split("s: ")[1].split(" global")[0])
    rmse = float(text.split("RMSE ")[1].split(" m")[0])
    assert n >= 1 and rmse < 0.1
