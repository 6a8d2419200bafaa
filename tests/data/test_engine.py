"""The conversion on datatrove's Slurm executor, against stand-ins for sbatch and srun that run
each job array's tasks at once on this machine: the job scripts datatrove writes, the pickled
pipeline each task loads, the final job's dependency, and the same output as a local run."""

import os
import stat
import sys
import textwrap

import pytest
from test_convert import same_output

from abot.cli import main
from abot.data.convert import convert
from abot.data.source import Source

SBATCH = """\
#!{python}
# Runs every array task of the job script now, in order, as Slurm would on its nodes.
import os, re, subprocess, sys
args, script = sys.argv[1:-1], sys.argv[-1]
text = open(script).read()
first, last = map(int, re.search(r"#SBATCH --array=(\\d+)-(\\d+)", text).group(1, 2))
env = dict(os.environ)
for a in args:
    if a.startswith("--export=ALL,"):
        env.update(kv.split("=", 1) for kv in a.removeprefix("--export=ALL,").split(","))
with open(os.environ["FAKE_SLURM_LOG"], "a") as log:
    log.write(" ".join(args) + " " + script + "\\n")
job = str(sum(1 for _ in open(os.environ["FAKE_SLURM_LOG"])))
for i in range(first, last + 1):
    env.update(SLURM_ARRAY_TASK_ID=str(i), SLURM_JOB_ID=job, SLURM_NODELIST="localhost")
    subprocess.run(["bash", script], env=env, check=True, stdout=sys.stderr)
print("Submitted batch job", job)
"""
SRUN = """\
#!/bin/bash
# srun [options] command ...: the command, here.
while [[ "$1" == -* ]]; do shift; [[ "$1" =~ ^[0-9]+$ ]] && shift; done
exec "$@"
"""
SCONTROL = """\
#!/bin/bash
# scontrol show hostnames LIST: one host per line (a plain list here).
[[ "$1 $2" == "show hostnames" ]] && echo "$3" | tr ',' '\\n'
"""


@pytest.fixture
def fake_slurm(tmp_path, monkeypatch):
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    fakes = {"sbatch": SBATCH.format(python=sys.executable), "srun": SRUN, "scontrol": SCONTROL}
    for name, text in fakes.items():
        path = bin_dir / name
        path.write_text(textwrap.dedent(text))
        path.chmod(path.stat().st_mode | stat.S_IEXEC)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    log = tmp_path / "sbatch.log"
    monkeypatch.setenv("FAKE_SLURM_LOG", str(log))
    return log


@pytest.mark.slow
def test_a_slurm_conversion_equals_a_local_one(tmp_path, fake_slurm, libero_root, capsys):
    from abot.data.engine import Slurm

    src = Source.from_preset("libero", libero_root)
    out = tmp_path / "out"
    assert (
        convert([src], out, episodes_per_task=2, slurm=Slurm(partition="cpu"), progress=False)
        is None
    )
    jobs = fake_slurm.read_text().splitlines()
    assert len(jobs) == 4  # the tasks, their stats merge, the final step, its stats merge
    assert "--dependency=afterok:1" in jobs[2]  # the final step waits for every task
    script = (tmp_path / "out.slurm" / "tasks" / "launch_script.slurm").read_text()
    assert "#SBATCH --partition=cpu" in script and "#SBATCH --array=0-2" in script
    assert f"source {sys.prefix}/bin/activate" in script
    assert not (tmp_path / "out.partial").exists()
    local = tmp_path / "local"
    convert([src], local, workers=1, progress=False)
    same_output(out, local)
    # The command line: submitted, then done (the stand-in runs the jobs at once).
    cli = tmp_path / "cli"
    args = f"convert libero:{libero_root} --out {cli} --slurm-partition cpu --slurm-time 0:30:00"
    assert main(args.split()) == 0
    assert "submitted 1 tasks" in capsys.readouterr().err
    same_output(cli, local)
