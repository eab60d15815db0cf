"""`colcon test` runs each package's own tests, and `colcon test-result` reports them.

The suite has one copy of every test, under tests/<area>/. Each ament_python package names its
area in its ``colcon.pkg`` (``pytest-args``), so pytest, started by colcon in the package's
folder, collects that area with the repository's pytest.ini; rccmarl_msgs (ament_cmake)
registers its tests with ``ament_add_pytest_test``.
"""

from __future__ import annotations

import os
import re
import subprocess
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[2]
WS = REPO / "ros_ws"
PYTHON_PACKAGES = ["rccmarl_common", "sim_node", "agent_node", "attacker_node", "trainer"]


def test_every_test_area_belongs_to_exactly_one_package():
    claimed: dict[str, str] = {}
    for pkg in PYTHON_PACKAGES:
        meta = yaml.safe_load((REPO / pkg / "colcon.pkg").read_text())
        for arg in meta["pytest-args"]:
            area = (REPO / pkg / arg).resolve()
            assert area.is_dir(), f"{pkg}/colcon.pkg names {arg}, which is not a folder"
            assert area.name not in claimed, f"{area.name} claimed by {claimed.get(area.name)}"
            claimed[area.name] = pkg
        assert "<test_depend>python3-pytest</test_depend>" in (REPO / pkg / "package.xml")\
            .read_text(), pkg
        assert '"test": ["pytest"]' in (REPO / pkg / "setup.py").read_text(), pkg
    cmake = (REPO / "rccmarl_msgs" / "CMakeLists.txt").read_text()
    for rel in re.findall(r"ament_add_pytest_test\(\w+ \"\$\{CMAKE_CURRENT_SOURCE_DIR\}/([^\"]+)",
                          cmake):
        assert (REPO / "rccmarl_msgs" / rel).is_file(), rel
    areas = {p.name for p in (REPO / "tests").iterdir()
             if p.is_dir() and any(p.glob("test_*.py"))}
    # tests/workspace holds the workspace's own tests (setup, style, ros2 stand-in, messages)
    assert areas - {"workspace"} == set(claimed)


def test_colcon_test_runs_a_packages_tests_and_test_result_reports_them(tmp_path):
    build, results = tmp_path / "build", tmp_path / "results"
    env = dict(os.environ)
    env.pop("PYTEST_ADDOPTS", None)
    run = subprocess.run(
        ["colcon", "--log-base", str(tmp_path / "log"), "test", "--base-paths", str(REPO),
         "--packages-select", "sim_node", "--build-base", str(build),
         "--test-result-base", str(results), "--event-handlers", "console_direct+",
         "--pytest-args", "-k", "risk"],
        cwd=WS, env=env, text=True, capture_output=True, timeout=300)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    # pytest ran the suite's tests/sim with the repository's configuration
    assert "configfile: pytest.ini" in run.stdout and "tests/sim/test_risk.py" in run.stdout
    passed = int(re.search(r"(\d+) passed", run.stdout).group(1))
    assert passed >= 5
    report = subprocess.run(
        ["colcon", "--log-base", str(tmp_path / "log"), "test-result", "--test-result-base",
         str(results), "--verbose"], cwd=WS, env=env, text=True, capture_output=True,
        timeout=60)
    assert report.returncode == 0, report.stdout + report.stderr
    assert f"Summary: {passed} tests, 0 errors, 0 failures, 0 skipped" in report.stdout



def test_rccmarl_msgs_build_registers_its_tests_with_ctest():
    """setup.sh builds with BUILD_TESTING on, so `colcon test` has rccmarl_msgs' tests to run."""
    listed = subprocess.run(["ctest", "--test-dir", str(WS / "build" / "rccmarl_msgs"), "-N"],
                            text=True, capture_output=True, timeout=60)
    assert listed.returncode == 0, listed.stderr
    assert re.search(r"Test +#\d+: messages$", listed.stdout, re.MULTILINE), listed.stdout
