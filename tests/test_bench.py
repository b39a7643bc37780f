"""Smoke test of the benchmark harness at a tiny size: it runs and reports; timings are not asserted."""
import json
import subprocess
import sys


def test_bench_tiny_smoke(tmp_path):
    out = tmp_path / "bench.json"
    r = subprocess.run([sys.executable, "-m", "preflow_ros.cli", "bench", "--size", "tiny", "--calls", "2",
                        "--latency-calls", "20", "--flow-steps", "3", "--threads", "1", "--profile", "--json", str(out),
                        "--executions", "plain,rtc"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    result = json.loads(out.read_text())
    # the plain fp32 reference rows first, then the measured configuration, each with its speed-up
    assert [(u["method"], u["reference"]) for u in result["updates"]] == [
        ("preflow", True), ("qam", True), ("editor", True), ("preflow", False), ("qam", False), ("editor", False)]
    for u in result["updates"]:
        assert u["full_update_gflop"] > 0 and u["full_update_ms"] > 0 and u["speedup_vs_reference"] > 0
        assert u["size"] == "tiny" and u["precision"] == "fp32"
    qam, preflow = result["updates"][4], result["updates"][3]
    assert qam["actor_grad_gflop"] > preflow["actor_grad_gflop"]  # counted work: QAM's backward solve costs more
    assert [(row["execution"], row["K"]) for row in result["latency"]] == [
        ("plain", 1), ("plain", 4), ("plain", 8), ("rtc", 1), ("rtc", 4), ("rtc", 8)]
    assert "| preflow | tiny | 1 | fp32 | gelu_tanh | 3 |" in r.stdout
    profile = result["updates"][0]["profile_ms"]
    assert profile["matmul"] > 0 and "outside aten ops (Python, autograd, profiler)" in profile
    assert "| matmul |" in r.stdout
    machine = result["machine"]  # every table names the CPU it ran on
    assert machine["cpu_model"] and machine["threads"] == 1 and "bf16_kernels" in machine and machine["torch"]
    assert r.stdout.startswith(f"Machine: {machine['cpu_model']} (")


def test_bench_compiled_networks_smoke():
    """`--compile` runs the update with torch.compile'd networks (reported like the eager numbers)."""
    r = subprocess.run([sys.executable, "-m", "preflow_ros.cli", "bench", "--size", "tiny", "--calls", "2",
                        "--latency-calls", "5", "--flow-steps", "2", "--threads", "1", "--methods", "preflow",
                        "--no-reference", "--compile"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    # one method: compiling is per module class (MLP, EnsembleMLP), the same for every method, and costs ~40 s
    assert "| preflow (compiled) | tiny | 1 | fp32 | gelu_tanh | 2 |" in r.stdout


def test_flop_count_includes_the_fused_linear_gelu():
    """Sampling forwards run oneDNN's fused linear + GELU; the counter must see the same matmul work."""
    import torch

    from trainer.networks import MLP
    from trainer.studies.bench import counted_flops

    mlp, x = MLP(64, (128,), 32), torch.randn(40, 64)
    expected = 2 * 40 * (64 * 128 + 128 * 32)
    assert counted_flops(lambda: mlp(x)) == expected
    with torch.no_grad():
        assert counted_flops(lambda: mlp(x)) == expected
