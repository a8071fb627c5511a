"""The tables in README.md and docs/ are the generated files they name, not typed copies."""
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_docs_tables_are_the_generated_files():
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "update_docs_tables.py"), "--check"],
                       capture_output=True, text=True)
    assert r.returncode == 0, f"run scripts/update_docs_tables.py: {r.stdout}{r.stderr}"


def test_a_stale_table_is_found(tmp_path):
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import update_docs_tables as u
    finally:
        sys.path.pop(0)
    text = "x\n<!-- table: lhdyn_ros/pretrained/compact_tcn_eval.md -->\n| typed |\n<!-- end table -->\ny\n"
    out = u.splice(text)
    assert "| typed |" not in out and (ROOT / "lhdyn_ros/pretrained/compact_tcn_eval.md").read_text().strip() in out
    assert u.splice(out) == out
