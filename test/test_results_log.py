"""The benchmarks' measurement-log helpers: the heading line and the atomic append."""
from lhdyn_ros.tools import results


def test_command_drops_the_markdown_destination_in_both_spellings_and_keeps_the_rest():
    argv = ["/x/benchmarks/bench_latency.py", "--runs", "3", "--markdown", "docs/r.md", "-p", "a:=b c",
            "--markdown=other.md"]
    assert results.command(argv) == "bench_latency.py --runs 3 -p 'a:=b c'"


def test_header_names_command_cores_and_load():
    line = results.header("4 flights", ["bench.py", "--x", "1"])
    assert line.startswith("`bench.py --x 1`: ") and " cores, load average " in line and line.endswith(", 4 flights")


def test_append_keeps_what_was_there_and_separates_runs_by_one_blank_line(tmp_path):
    path = tmp_path / "log.md"
    results.append(path, ["first", "", "| a |"])
    path.write_text(path.read_text() + "tail without newline")
    results.append(path, ["second"])
    assert path.read_text() == "first\n\n| a |\ntail without newline\n\nsecond\n"
    assert [p.name for p in tmp_path.iterdir()] == ["log.md"]  # no temporary file left
