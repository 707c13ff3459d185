"""The recorded smoke tier: every script still reproduces its recorded returns, and the check
bites: a copy of a script with a planted bug fails it, an untouched copy passes."""

import json
import os
import shutil
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPTS = ["gsf_ppo_cartpole.py", "gsf_ppo_cheetah.py", "gsf_ppo_hopper.py"]
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

import regress  # noqa: E402

# Real bugs, each a one-line change someone could make by accident.
PLANTED_BUGS = {
    "flipped advantage sign": ("pg_loss = torch.max(-mb_adv * ratio, -mb_adv * ratio.clamp(",
                               "pg_loss = torch.max(mb_adv * ratio, mb_adv * ratio.clamp("),
    "dropped KL term": ("return recon + beta * kl, recon, kl", "return recon, recon, kl"),
    "goals never refreshed": ("if global_step - last_refresh_step >= args.goal_refresh_every:", "if False:"),
}


def run_regress(script, *flags):
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    cmd = [sys.executable, os.path.join(ROOT, "benchmarks", "regress.py"), script, "--tier", "smoke", *flags]
    return subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT, timeout=900)


@pytest.mark.parametrize("script", SCRIPTS)
def test_smoke_tier_reproduces_the_recorded_returns(script):
    # seed 1 of the three recorded: on the recorded platform it must match to the last bit, as each seed must;
    # `python benchmarks/regress.py SCRIPT --tier smoke` reruns all three
    result = run_regress(script, "--seeds", "1")
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-2000:]
    assert "PASS" in result.stdout


def copy_with(tmp_path, original: str, replacement: str):
    source = open(os.path.join(ROOT, "gsf_ppo_cartpole.py")).read()
    assert source.count(original) == 1, f"the planted bug no longer applies: {original!r}"
    path = tmp_path / "gsf_ppo_cartpole.py"
    path.write_text(source.replace(original, replacement))
    return str(path)


@pytest.fixture(scope="module")
def this_machines_record(tmp_path_factory):
    """Seed 1 of the smoke tier recorded here, from the untouched script: the committed record was made on
    one CPU model, and on any other the rule is the seed-spread tolerance, which a 6k-step run cannot be
    expected to fail on these bugs; against a record of this machine the exact rule applies everywhere."""
    record = str(tmp_path_factory.mktemp("record") / "gsf_ppo_cartpole.smoke.json")
    result = run_regress(os.path.join(ROOT, "gsf_ppo_cartpole.py"), "--write", "--seeds", "1", "--record", record)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-2000:]
    return record


@pytest.mark.parametrize("bug", list(PLANTED_BUGS))
def test_a_planted_bug_fails_the_check(tmp_path, bug, this_machines_record):
    script = copy_with(tmp_path, *PLANTED_BUGS[bug])
    result = run_regress(script, "--record", this_machines_record, "--seeds", "1")
    assert "rule: exact equality" in result.stdout, result.stdout[-3000:]
    assert result.returncode == 1, f"{bug} was not caught:\n{result.stdout[-3000:]}\n{result.stderr[-2000:]}"
    assert "REGRESSION" in result.stdout and "DIFFERS" in result.stdout


def test_an_untouched_copy_passes(tmp_path, this_machines_record):
    script = tmp_path / "gsf_ppo_cartpole.py"
    shutil.copy(os.path.join(ROOT, "gsf_ppo_cartpole.py"), script)
    result = run_regress(str(script), "--record", this_machines_record, "--seeds", "1")
    assert "rule: exact equality" in result.stdout, result.stdout[-3000:]
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-2000:]


def evals(*returns, value_loss=1.0):
    return {"evals": [{"step": 1000 * (i + 1), "episodic_return": r, "success_rate": 0.0, "returns": [r]}
                      for i, r in enumerate(returns)], "final_scalars": {"losses/value_loss": value_loss}}


def test_tolerance_rule_passes_seed_noise_and_fails_a_collapse():
    """Off the recorded platform the rule is statistical: scores within the seed spread pass."""
    record = {"runs": {"1": evals(100, 300, 310), "2": evals(90, 280, 330), "3": evals(120, 350, 290)}}
    noisy = {1: evals(80, 260, 300), 2: evals(110, 300, 320), 3: evals(100, 330, 280)}
    collapsed = {1: evals(20, 30, 25), 2: evals(10, 40, 35), 3: evals(15, 20, 30)}
    assert regress.compare(record, noisy, exact=False)
    assert not regress.compare(record, collapsed, exact=False)
    assert not regress.compare(record, {1: {}, 2: evals(90, 280, 330), 3: evals(120, 350, 290)}, exact=False)


def test_exact_rule_fails_on_any_difference():
    record = {"runs": {"1": evals(100, 300, 310)}}
    assert regress.compare(record, {1: evals(100, 300, 310)}, exact=True)
    assert not regress.compare(record, {1: evals(100, 300, 310.0000001)}, exact=True)
    # equal returns (a hopper that never hops) but a different training curve
    assert not regress.compare(record, {1: evals(100, 300, 310, value_loss=1.0001)}, exact=True)


def test_the_fingerprint_tells_simd_paths_apart():
    """One CPU model name can cover machines with and without AVX-512, whose runs differ: the fingerprint
    carries the SIMD path torch takes and any variable that narrows it, so such records never meet the exact rule."""
    code = "import json, sys; sys.path.insert(0, 'benchmarks'); import regress; print(json.dumps(regress.platform_fingerprint()))"

    def fingerprint(**forced):
        env = {k: v for k, v in os.environ.items() if k not in regress.SIMD_OVERRIDES}
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                             env={**env, **forced}, check=True).stdout
        return json.loads(out)

    plain, narrowed = fingerprint(), fingerprint(ATEN_CPU_CAPABILITY="default")
    assert "simd_overrides" not in plain and plain["simd"] in ("AVX512", "AVX2", "DEFAULT", "ZVECTOR", "SVE256")
    assert narrowed["simd"] == "DEFAULT" and narrowed["simd_overrides"] == {"ATEN_CPU_CAPABILITY": "default"}
    assert plain != narrowed
    # NumPy's own dispatch, which torch's capability does not show (AVX512_SPR: a target few CPUs have, so nothing moves)
    numpy_narrowed = fingerprint(NPY_DISABLE_CPU_FEATURES="AVX512_SPR")
    assert numpy_narrowed["simd"] == plain["simd"]
    assert numpy_narrowed["simd_overrides"] == {"NPY_DISABLE_CPU_FEATURES": "AVX512_SPR"}
    # A preloaded library can replace MKL's vendor check (benchmarks/mkl_intel_path.c); libm, loaded anyway, moves nothing
    preloaded = fingerprint(LD_PRELOAD="libm.so.6")
    assert preloaded["simd"] == plain["simd"] and preloaded["simd_overrides"] == {"LD_PRELOAD": "libm.so.6"}


def test_the_hint_names_the_records_path_only_where_it_differs():
    intel = {"cpu": "Intel(R) Xeon(R) Processor"}
    amd = {"cpu": "AMD EPYC 7B13", "simd": "AVX512"}
    assert "mkl_intel_path.c" in regress.exact_path_hint(intel, amd)
    assert regress.exact_path_hint(intel, {**amd, "simd_overrides": {"LD_PRELOAD": "/tmp/libmkl_intel_path.so"}}) is None
    assert regress.exact_path_hint(intel, {"cpu": "Intel(R) Xeon(R) Processor", "simd": "AVX512"}) is None
    avx2 = {"cpu": "AMD EPYC 7B13", "simd": "AVX2"}
    assert regress.exact_path_hint(intel, avx2) is None  # measured only on an AMD machine with AVX-512
    assert "ONEDNN_MAX_CPU_ISA=AVX2" in regress.exact_path_hint(avx2, amd)
    assert regress.exact_path_hint(avx2, {**amd, "simd_overrides": {"ONEDNN_MAX_CPU_ISA": "AVX2"}}) is None
    assert regress.exact_path_hint(amd, amd) is None


def test_commit_is_dirty_for_a_changed_script_not_for_a_written_record(tmp_path):
    def git(*args):
        subprocess.run(["git", *args], cwd=tmp_path, check=True, capture_output=True)

    git("init", "-q")
    (tmp_path / "benchmarks" / "recorded").mkdir(parents=True)
    (tmp_path / "script.py").write_text("x = 1\n")
    (tmp_path / "benchmarks" / "recorded" / "r.json").write_text("{}\n")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "init")
    clean = regress.git_commit(str(tmp_path))
    assert len(clean) == 40, clean
    (tmp_path / "benchmarks" / "recorded" / "r.json").write_text('{"a": 1}\n')  # a sweep writing its record
    assert regress.git_commit(str(tmp_path)) == clean
    (tmp_path / "script.py").write_text("x = 2\n")
    assert regress.git_commit(str(tmp_path)) == clean + "-dirty"
