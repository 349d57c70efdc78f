"""The SLURM job scripts of docs/scaling.md (scripts/slurm/): each parses, and a dry run under the
variables SLURM sets prints a clfnet command that clfnet's own parser and config checks accept,
with the shard, devices and nodes the allocation asks for. No scheduler is needed."""

import shlex
import subprocess
from pathlib import Path

import pytest

from clfnet.cli import build_parser
from clfnet.config import parse_overrides
from clfnet.data.generate import parse_shard
from clfnet.lit.config import load_config
from clfnet.lit.run import first_process
from clfnet.sweep import load_sweep

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = sorted((REPO / "scripts" / "slurm").glob("*.sbatch"))


def dry_run(script: Path, **env) -> subprocess.CompletedProcess:
    base = {"PATH": "/usr/bin:/bin", "CLFNET_DRY_RUN": "1"}
    return subprocess.run(
        ["bash", str(script)], env={**base, **env}, cwd=REPO, capture_output=True, text=True
    )


def clfnet_args(result) -> list[str]:
    """The arguments after ``python -m clfnet`` of the one command a dry run printed."""
    assert result.returncode == 0, result.stderr
    (line,) = result.stdout.strip().splitlines()
    words = shlex.split(line)
    return words[words.index("clfnet") + 1 :]


def test_every_script_parses():
    assert {p.name for p in SCRIPTS} == {"generate.sbatch", "sweep.sbatch", "train-ddp.sbatch"}
    for script in SCRIPTS:
        assert subprocess.run(["bash", "-n", str(script)]).returncode == 0, script


def test_the_generate_array_splits_the_blocks_between_its_tasks():
    blocks = 586  # 150,000 samples in blocks of 256
    owners = {}
    for task in range(4):
        args = build_parser().parse_args(
            clfnet_args(
                dry_run(
                    REPO / "scripts/slurm/generate.sbatch",
                    SLURM_ARRAY_TASK_ID=str(task),
                    SLURM_ARRAY_TASK_COUNT="4",
                    SLURM_CPUS_PER_TASK="16",
                )
            )
        )
        assert args.command == "generate" and args.samples == 150000 and args.workers == 16
        k, m = parse_shard(args.shard)
        owners.update({b: owners.get(b, []) + [task] for b in range(blocks) if b % m == k})
    assert sorted(owners) == list(range(blocks)) and all(len(t) == 1 for t in owners.values())
    outside = dry_run(REPO / "scripts/slurm/generate.sbatch")
    assert outside.returncode != 0 and "submit this as an array job" in outside.stderr


def test_the_ddp_job_trains_on_every_gpu_of_every_node():
    env = {"SLURM_NTASKS_PER_NODE": "4", "SLURM_NNODES": "2", "SLURM_CPUS_PER_TASK": "6"}
    missing = dry_run(REPO / "scripts/slurm/train-ddp.sbatch", **env)
    assert missing.returncode != 0 and "MLFLOW_TRACKING_URI" in missing.stderr
    result = dry_run(
        REPO / "scripts/slurm/train-ddp.sbatch", MLFLOW_TRACKING_URI="http://trackhost:5001", **env
    )
    assert result.stdout.startswith("srun ")
    args = build_parser().parse_args(clfnet_args(result))
    config = load_config(args.config, parse_overrides(args.set))
    assert (config.trainer.strategy, config.trainer.devices, config.trainer.num_nodes) == ("ddp", 4, 2)
    assert config.data.num_workers == 6


def test_the_sweep_array_runs_one_worker_per_task_on_the_shared_study():
    env = {"MLFLOW_TRACKING_URI": "http://trackhost:5001", "SLURM_CPUS_PER_TASK": "4"}
    missing = dry_run(REPO / "scripts/slurm/sweep.sbatch", **env)
    assert missing.returncode != 0 and "CLFNET_OPTUNA_URL" in missing.stderr
    url = "postgresql://clfnet:pw@dbhost/optuna"
    args = build_parser().parse_args(
        clfnet_args(dry_run(REPO / "scripts/slurm/sweep.sbatch", CLFNET_OPTUNA_URL=url, **env))
    )
    assert args.command == "sweep" and args.storage == url and args.workers == 1
    sweep = load_sweep(args.config, parse_overrides(args.set))
    assert sweep.overrides["data"]["num_workers"] == 4


@pytest.mark.parametrize(
    "env, first",
    [
        ({}, True),
        ({"SLURM_PROCID": "0", "SLURM_LOCALID": "0"}, True),
        ({"SLURM_PROCID": "5"}, False),  # srun's rank 5: it must not take the run's lock
        ({"LOCAL_RANK": "1"}, False),  # Lightning's launcher
        ({"LOCAL_RANK": "0", "NODE_RANK": "1"}, False),
    ],
)
def test_only_rank_zero_holds_the_run_lock(monkeypatch, env, first):
    for key in ("LOCAL_RANK", "NODE_RANK", "SLURM_PROCID"):
        monkeypatch.delenv(key, raising=False)
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    assert first_process() is first
