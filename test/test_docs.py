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


def test_the_architecture_diagram_is_drawn_by_its_script(tmp_path):
    """docs/architecture.png is what scripts/architecture_diagram.py draws (same size), and the picture
    names every node of the package."""
    import matplotlib.image

    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import architecture_diagram as a
    finally:
        sys.path.pop(0)
    out = a.draw(tmp_path / "architecture.png")
    assert matplotlib.image.imread(out).shape == matplotlib.image.imread(ROOT / "docs" / "architecture.png").shape
    nodes = {p.stem for p in (ROOT / "lhdyn_ros" / "node").glob("*_node.py")}
    drawn = " ".join(text for _, _, text, _ in a.PROCESSES.values())
    assert nodes <= set(drawn.replace("\n", " ").split()), nodes
