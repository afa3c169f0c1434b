"""fatjax.util.xla: the command lines' XLA:CPU code generation flag."""

import math
import os
import subprocess
import sys

from fatjax.util.xla import FLAG, OPTION, use_cpu_defaults


def test_flag_is_appended_to_the_users_flags():
    env = {"XLA_FLAGS": "--xla_dump_to=/tmp/x"}
    assert use_cpu_defaults(env)
    assert env["XLA_FLAGS"] == f"--xla_dump_to=/tmp/x {FLAG}"
    assert not use_cpu_defaults(env)  # a second call adds nothing
    assert env["XLA_FLAGS"].count(OPTION) == 1


def test_the_users_own_setting_and_the_off_switch_win():
    env = {"XLA_FLAGS": f"--{OPTION}=true"}
    assert not use_cpu_defaults(env) and env["XLA_FLAGS"] == f"--{OPTION}=true"
    env = {"FATJAX_XLA_DEFAULTS": "off"}
    assert not use_cpu_defaults(env) and "XLA_FLAGS" not in env
    env = {}
    assert use_cpu_defaults(env) and env["XLA_FLAGS"] == FLAG


def test_the_suite_runs_the_command_lines_code_generation():
    assert FLAG in os.environ.get("XLA_FLAGS", "")  # tests/conftest.py


def test_the_installed_xla_accepts_the_flag():
    # An XLA that no longer knows the option aborts at its first computation: this is where we learn it.
    env = {**os.environ, "XLA_FLAGS": FLAG, "FATJAX_XLA_DEFAULTS": "on"}
    code = "import jax.numpy as jnp; print(float(jnp.sin(1.0) + 1))"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert abs(float(out.stdout.strip()) - (math.sin(1.0) + 1)) < 1e-6
