import re

from quadlib.core.paths import REPO_ROOT
from quadlib.reproduction.choices import choices_markdown


def test_readme_choices_table_matches_the_code():
    text = (REPO_ROOT / "README.md").read_text()
    block = re.search(r"<!-- choices:start -->\n(.*?)\n<!-- choices:end -->", text, re.S)
    assert block, "README has no choices block"
    assert block.group(1).strip() == choices_markdown().strip(), (
        "README's choices table is out of date; paste quadlib.reproduction.choices.choices_markdown() into it")


def test_readme_states_the_two_commands_first():
    text = (REPO_ROOT / "README.md").read_text()
    first_code = re.search(r"```bash\n(.*?)```", text, re.S).group(1)
    assert "make reproduce" in first_code and "make test" in first_code


def test_readme_glance_matches_the_results():
    from quadlib.core.paths import RESULTS_DIR
    from quadlib.reproduction.profile_report import glance_markdown

    text = (REPO_ROOT / "README.md").read_text()
    block = re.search(r"<!-- glance:start -->\n(.*?)\n<!-- glance:end -->", text, re.S)
    assert block, "README has no 'results at a glance' block"
    assert block.group(1).strip() == glance_markdown(RESULTS_DIR).strip(), (
        "README's results-at-a-glance block is out of date; paste "
        "quadlib.reproduction.profile_report.glance_markdown(RESULTS_DIR) into it")


def test_readme_formation_speed_table_matches_the_benchmark():
    import json

    from quadlib.core.paths import RESULTS_DIR
    from quadlib.reproduction.bench_formation import markdown_table

    text = (REPO_ROOT / "README.md").read_text()
    block = re.search(r"<!-- formation-speed:start -->\n(.*?)\n<!-- formation-speed:end -->", text, re.S)
    assert block, "README has no formation-speed block"
    section = json.loads((RESULTS_DIR / "bench.json").read_text())["formation_speed"]
    assert block.group(1).strip() == markdown_table(section).strip(), (
        "README's formation-speed table is out of date; paste quadlib.reproduction.bench_formation.markdown_table("
        "results/bench.json['formation_speed']) into it")
