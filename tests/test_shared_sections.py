"""The three scripts repeat each other on purpose; their shared sections must stay identical.

Each script marks its shared sections with `# === shared: NAME ===` ... `# === end shared ===`.
A change to one copy belongs in all three; this test names the section and the files that differ.
"""

import os
import re

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPTS = ["gsf_ppo_cartpole.py", "gsf_ppo_cheetah.py", "gsf_ppo_hopper.py"]
EXPECTED_SECTIONS = ["plumbing", "vae", "goal space", "goal selection", "intrinsic reward", "agent",
                     "start-up checks", "training loop"]
SECTION = re.compile(r"^# === shared: (.+?) ===\n(.*?)^# === end shared ===$", re.M | re.S)


def shared_sections(text: str) -> dict:
    sections = {}
    for match in SECTION.finditer(text):
        assert match.group(1) not in sections, f"section {match.group(1)!r} marked twice"
        sections[match.group(1)] = match.group(2)
    return sections


def drift(texts: dict) -> list:
    """[(section, [files whose copy differs from the majority])] for the given file texts."""
    per_file = {name: shared_sections(text) for name, text in texts.items()}
    problems = []
    names = sorted({s for sections in per_file.values() for s in sections})
    for section in names:
        copies = {name: sections.get(section) for name, sections in per_file.items()}
        versions = [c for c in copies.values() if c is not None]
        majority = max(set(versions), key=versions.count)
        differing = sorted(name for name, c in copies.items() if c != majority)
        if differing:
            problems.append((section, differing))
    return problems


def read_scripts():
    return {name: open(os.path.join(ROOT, name)).read() for name in SCRIPTS}


def test_every_script_marks_the_same_shared_sections():
    for name, text in read_scripts().items():
        assert list(shared_sections(text)) == EXPECTED_SECTIONS, name


def test_shared_sections_are_identical_across_scripts():
    problems = drift(read_scripts())
    assert not problems, "shared sections drifted: " + "; ".join(
        f"section {section!r} differs in {', '.join(files)}" for section, files in problems)


def test_drift_is_detected_and_named():
    texts = read_scripts()
    texts["gsf_ppo_hopper.py"] = texts["gsf_ppo_hopper.py"].replace("args.gamma * args.gae_lambda", "args.gae_lambda", 1)
    problems = drift(texts)
    assert problems and all(files == ["gsf_ppo_hopper.py"] for _, files in problems)
    assert [section for section, _ in problems] == ["training loop"]
