"""Every subcommand answers --help, and the top-level help lists them without importing the heavy parts."""

import subprocess
import sys

import pytest

from xsection_toolkit.cli import COMMANDS


@pytest.mark.parametrize("command", ["render-scene", *COMMANDS])
def test_every_subcommand_has_help(command):
    r = subprocess.run([sys.executable, "-m", "xsection_toolkit.cli", command, "--help"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert f"usage: xsection {command}" in r.stdout and "--" in r.stdout


def test_top_level_help_is_light():
    code = "import sys; from xsection_toolkit.cli import build_parser; build_parser(only='');" \
           "print('torch' in sys.modules, 'bpy' in sys.modules)"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.stdout.split() == ["False", "False"], r.stdout + r.stderr


def test_dataset_render_flags_override_the_config():
    import argparse

    from xsection_toolkit.pipelines.synthetic import cli_add_arguments, config_from_args

    p = argparse.ArgumentParser()
    cli_add_arguments(p)
    out = ["--out", "unused"]
    config = config_from_args(p.parse_args([*out, "--rgb-grid", "frame", "--region", "crop", "--samples", "8"]))
    assert (config["render"]["rgb_grid"], config["render"]["region"], config["render"]["samples"]) == ("frame", "crop", 8)
    assert config_from_args(p.parse_args(out))["render"]["rgb_grid"] == "crop"  # the default
    with pytest.raises(SystemExit):
        p.parse_args([*out, "--rgb-grid", "half"])
    from xsection_toolkit.dataset_spec.config import ConfigError, load_config

    with pytest.raises(ConfigError, match=r"field 'render\.rgb_grid': 'half' is not one of"):
        load_config(None, {"render": {"rgb_grid": "half"}})
