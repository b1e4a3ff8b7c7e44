"""The forkserver preload of async env workers: what the workers would otherwise import again each."""

import json
import subprocess
import sys
import types

import numpy as np
import pytest

from lerobot_sodp.envs import vector


@pytest.fixture
def fake_main(monkeypatch):
    main = types.ModuleType("__main__")
    monkeypatch.setitem(sys.modules, "__main__", main)
    return main


def test_main_modules_are_where_the_main_scripts_globals_come_from(fake_main, monkeypatch):
    # a console script: `from lerobot_sodp.scripts.finetune import main`, plus `import numpy as np`
    fake_main.__spec__ = None
    fake_main.main = json.dumps
    fake_main.np = np
    fake_main.value = 3  # plain data names no module
    made = types.ModuleType("made_at_run_time")  # no spec: the forkserver might fail to import it
    monkeypatch.setitem(sys.modules, "made_at_run_time", made)
    fake_main.made = made
    assert vector.main_modules() == ["json", "numpy"]


def test_a_main_run_with_dash_m_preloads_that_module(fake_main):
    fake_main.__spec__ = types.SimpleNamespace(name="json.decoder")
    fake_main.loads = json.loads
    assert vector.main_modules() == ["json.decoder", "json"]
    fake_main.__spec__ = types.SimpleNamespace(name="pkg.__main__")  # `python -m pkg` is re-run as __main__
    assert vector.main_modules() == ["json"]


def test_the_real_cli_main_preloads_the_finetune_script():
    """`lerobot-sodp-finetune` as the console script writes it: the workers' re-run of it must find
    lerobot_sodp.scripts.finetune (and with it LeRobot's configs and policies) already imported."""
    script = "from lerobot_sodp.scripts.finetune import main\nfrom lerobot_sodp.envs import vector\n"
    script += "print(vector.main_modules())\n"
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    assert "'lerobot_sodp.scripts.finetune'" in out.stdout
