"""BLAS threads are limited at run time, after numpy has loaded its BLAS (as in a notebook)."""

import subprocess
import sys

import pytest

from rhalc_viz.threads import limit_blas_threads


def test_limit_after_numpy_is_loaded_reaches_every_blas():
    code = (
        "import numpy, threadpoolctl\n"
        "from rhalc_viz.threads import limit_blas_threads\n"
        "limit_blas_threads(1)\n"
        "blas = threadpoolctl.threadpool_info()\n"
        "assert blas and all(lib['num_threads'] == 1 for lib in blas if lib['user_api'] == 'blas'), blas\n"
    )
    env = {"PATH": "/usr/bin:/bin", "OPENBLAS_NUM_THREADS": "2"}  # the environment asks for 2
    run = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr


@pytest.mark.parametrize("n", [0, -1, 1.5, True])
def test_limit_needs_a_whole_positive_number(n):
    with pytest.raises(ValueError, match="whole number of threads"):
        limit_blas_threads(n)


def _blas_threads_after(code: str, tmp_path) -> str:
    """Run `code` in a fresh interpreter whose environment asks for 2 BLAS threads, then print the
    thread counts of every BLAS pool."""
    code += (
        "\nimport threadpoolctl\n"
        "print(sorted({lib['num_threads'] for lib in threadpoolctl.threadpool_info() if lib['user_api'] == 'blas'}))\n"
    )
    env = {"PATH": "/usr/bin:/bin", "OPENBLAS_NUM_THREADS": "2", "HOME": str(tmp_path)}
    run = subprocess.run([sys.executable, "-c", code], env=env, cwd=tmp_path, capture_output=True, text=True,
                         timeout=300)
    assert run.returncode == 0, run.stderr
    return run.stdout.strip().splitlines()[-1]


def test_run_and_the_app_limit_blas_to_one_thread(tmp_path):
    """As the sweep and reproduce workers do, so that a seed gives the same run under every command."""
    assert _blas_threads_after("import numpy", tmp_path) == "[2]"  # the environment's default
    run = ("from rhalc_viz.cli import main\n"
           "main(['run', '--steps', '1', '--learning-only', '--no-record', '--out', 'run'])")
    assert _blas_threads_after(run, tmp_path) == "[1]"
    app = ("from rhalc_viz.sim.config import SimConfig\n"
           "from rhalc_viz.viewer import ViewerApp\n"
           "app = ViewerApp(SimConfig(scenario='online-al', steps=1), port=0, speed=0).start()\n"
           "app.stop()")
    assert _blas_threads_after(app, tmp_path) == "[1]"


def test_the_library_limits_blas_inside_its_heavy_calls_only(tmp_path):
    """Fitting, planning and a simulation's steps run at one BLAS thread in a program that set
    nothing, and the program's own limit (here the environment's 2) is back after each call."""
    code = (
        "import threadpoolctl\n"
        "from rhalc_viz import Controller, ControllerConfig, DynamicsModels, SimConfig, Simulation, Track\n"
        "from rhalc_viz.models.gp import GP\n"
        "from rhalc_viz.models.stack import GPStack\n"
        "seen = set()\n"
        "def spy(original):\n"
        "    def inner(*args, **kwargs):\n"
        "        seen.update(lib['num_threads'] for lib in threadpoolctl.threadpool_info() if lib['user_api'] == 'blas')\n"
        "        return original(*args, **kwargs)\n"
        "    return inner\n"
        "GP.__init__ = spy(GP.__init__)\n"
        "GPStack.linearize = spy(GPStack.linearize)\n"
        "def after():\n"
        "    return {lib['num_threads'] for lib in threadpoolctl.threadpool_info() if lib['user_api'] == 'blas'}\n"
        "sim = Simulation(SimConfig(scenario='online-al', steps=30, seed=1))\n"
        "for _ in range(25):\n"
        "    sim.step()\n"
        "assert after() == {2}, after()\n"
        "models = DynamicsModels.fit(sim.learner.data)\n"
        "assert after() == {2}, after()\n"
        "track = Track.from_name('ucb')\n"
        "plan = Controller().plan([0.5, 0.0, 0.0, 0.8], models, ControllerConfig(), track=track)\n"
        "assert plan.status != 'fallback', plan.reason\n"
        "assert seen == {1}, seen\n"
    )
    assert _blas_threads_after(code, tmp_path) == "[2]"
