"""Population training: N seeds in one process, their learning steps batched along a seed axis."""

import json

import numpy as np
import pytest
import torch

from bmil.algos.population import Population, population_outs, seed_clip_
from bmil.algos.presets import make_config, override
from bmil.algos.trainer import Trainer
from bmil.cli import main

TASK = "InvertedPendulum-P"
SMALL = ["rollout.num_envs=4", "rollout.num_expert_streams=2", "rollout.replay_streams=2", "rollout.num_demos=5",
         "run.final_eval_episodes=2", "run.eval_episodes=2", "run.log_every=1"]


def small(algo="bmil", seed=0, *sets):
    cfg = make_config(algo, TASK, seed, progress=False, eval_every=0)
    override(cfg, SMALL + list(sets))
    cfg.run.timesteps = 4 * 5 * 12
    return cfg


def _rel(a: dict, b: dict) -> float:
    return max(abs(a[k] - b[k]) / (abs(b[k]) + 1e-6) for k in b if k in a)


@pytest.mark.parametrize("algo,sets", [("bmil", ()), ("gail-rr", ()), ("bmil", ("model.belief=lstm",))])
def test_each_seed_of_a_population_matches_its_single_seed_run(tmp_path, algo, sets):
    """Seed k of a population gives the first update's losses of a single run with seed k to 1e-5
    (the batched matrix products round differently from the per-seed ones)."""
    seeds = [0, 3]
    pop = Population(small(algo, 0, *sets), seeds, population_outs(tmp_path / "pop", seeds))
    singles = [Trainer(small(algo, s, *sets), tmp_path / f"single{s}") for s in seeds]
    first = pop.update()
    for p, tr in zip(first, singles):
        s = tr.update()
        assert set(p) == set(s)
        assert _rel(p, s) < 1e-5, (p, s)
    assert _rel(first[0], first[1]) > 1e-3  # the seeds differ


@pytest.mark.parametrize("algo,graph", [("bmil", "rerun"), ("bmil", "kept"), ("gail-rf", "kept")])
def test_each_seed_of_a_population_follows_its_single_seed_run_across_updates(tmp_path, algo, graph):
    """Seed k's statistics follow its single run's for several updates: with the kept graph (later
    updates run backward through the earlier ones' graph; a population that cut it each update
    would differ by the second update's norm), and while one seed's replay is ready and the other's
    not yet (here seed 0's replay starts at the second update, seed 3's at the third)."""
    seeds, sets = [0, 3], (f"rollout.tbptt_graph={graph}",)
    pop = Population(small(algo, 0, *sets), seeds, population_outs(tmp_path / "pop", seeds))
    singles = [Trainer(small(algo, s, *sets), tmp_path / f"single{s}") for s in seeds]
    cut = Trainer(small(algo, 0, "rollout.tbptt_updates=1"), tmp_path / "cut")
    apart = []
    for u in range(4):
        got = pop.update()
        for p, tr in zip(got, singles):
            s = tr.update()
            assert set(p) == set(s), (u, set(p) ^ set(s))
            assert _rel(p, s) < 1e-4, (u, p, s)
        c = cut.update()
        apart.append(abs(got[0]["grad_norm"] - c["grad_norm"]) / c["grad_norm"])
    assert apart[0] < 1e-4 and max(apart[1:]) > 2e-2, apart  # the history since the cut mattered


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_a_population_on_cuda_matches_the_cpu_population_and_resumes(tmp_path, device="cuda"):
    """--device cuda with --seeds: each seed's first updates as on the CPU (its noise comes from a CPU
    generator; GPU kernels round differently), and the population resumes from its checkpoints there."""
    seeds = [0, 1]
    rows = {}
    for dev in ("cpu", device):
        pop = Population(small("bmil", 0, f"run.device={dev}"), seeds, population_outs(tmp_path / dev, seeds))
        rows[dev] = [pop.update() for _ in range(3)]
    for it_cpu, it_dev in zip(rows["cpu"], rows[device]):
        for a, b in zip(it_cpu, it_dev):
            for k in ("disc_loss", "policy_loss", "value_loss"):
                assert abs(a[k] - b[k]) <= 1e-3 * (abs(a[k]) + 1e-3), k
    for m in pop.members:  # stopped after 3 updates
        m.out.mkdir(parents=True)
        m.save_checkpoint()
    outs = [m.out for m in pop.members]
    again = Population(small("bmil", 0, f"run.device={device}"), seeds, outs)
    summaries = again.train(resume=True)
    assert [s["agent_steps"] for s in summaries] == [240, 240]
    assert all(np.isfinite(s["final_return_mean"]) for s in summaries)
    assert all(p.device.type == device for p in again.params.values())
    for out in outs:  # resumed at update 4, not started again
        assert (out / "metrics.csv").read_text().splitlines()[1].startswith("4,")


def test_per_seed_clip_is_clip_grad_norm_of_each_seed():
    torch.manual_seed(0)
    grads = [torch.randn(3, 4, 5) * torch.tensor([0.01, 1.0, 10.0])[:, None, None], torch.randn(3, 7)]
    ref = [[g[k].clone() for g in grads] for k in range(3)]
    norms = seed_clip_(grads, 0.5)
    for k in range(3):
        params = [torch.nn.Parameter(torch.zeros_like(g)) for g in ref[k]]
        for p, g in zip(params, ref[k]):
            p.grad = g.clone()
        total = torch.nn.utils.clip_grad_norm_(params, 0.5)
        torch.testing.assert_close(norms[k], total)
        for p, g in zip(params, grads):
            torch.testing.assert_close(g[k], p.grad)


def test_a_nonfinite_seed_stops_alone_and_keeps_its_checkpoint(tmp_path, capsys):
    seeds = [0, 1, 2]
    outs = population_outs(tmp_path, seeds)
    pop = Population(small(), seeds, outs)
    for m in pop.members:
        m.out.mkdir(parents=True)
        m.begin(resume=False)
    pop.update()
    for m in pop.members:
        m.save_checkpoint()
    saved = (outs[1] / "checkpoint.pt").read_bytes()
    with torch.no_grad():  # seed 1's critic goes bad
        pop.params["critic.0.weight"][1].fill_(float("nan"))
    stats = pop.update()
    assert [m.cfg.seed for m in pop.members] == [0, 2] and len(stats) == 2
    assert "seed 1 stopped: non-finite loss" in capsys.readouterr().out
    assert (outs[1] / "checkpoint.pt").read_bytes() == saved
    for m in pop.members:
        assert all(torch.isfinite(p).all() for p in m.model.parameters())
    assert all(np.isfinite(s["policy_loss"]) for s in pop.update())


def test_population_cli_writes_single_seed_folders_and_resumes(tmp_path):
    """`bmil train --seeds` writes OUT/seed<k> as single runs do; a run stopped part way resumes as a
    whole, and a member's checkpoint also resumes as a single-seed run."""
    args = ["train", "--task", TASK, "--seeds", "0,1", "--timesteps", "240", "--out", str(tmp_path), "--no-progress",
            "--eval-every", "0"] + [x for s in SMALL for x in ("--set", s)]
    assert main(args) == 0
    for k in (0, 1):
        s = json.loads((tmp_path / f"seed{k}" / "summary.json").read_text())
        assert s["seed"] == k and s["agent_steps"] == 240 and s["eval_episodes"] == 2
        assert (tmp_path / f"seed{k}" / "model.pt").exists() and (tmp_path / f"seed{k}" / "metrics.csv").exists()
    a, b = (json.loads((tmp_path / f"seed{k}" / "summary.json").read_text())["final_return_mean"] for k in (0, 1))
    # one member resumed alone as a single-seed run: the checkpoint is the single-run format
    cfg = small(seed=1)
    cfg.run.timesteps = 240
    tr = Trainer(cfg, tmp_path / "seed1")
    tr.load_checkpoint(tmp_path / "seed1" / "checkpoint.pt")
    assert tr.updates == 12 and tr.agent_steps == 240
    assert np.isfinite(a) and np.isfinite(b)


def test_a_population_resumes_as_a_whole_even_from_checkpoints_of_different_updates(tmp_path):
    """Killed between two members' checkpoints, a population resumes: the member behind trains alone
    up to the other, then they go on together to the end."""
    seeds = [0, 1]
    outs = population_outs(tmp_path, seeds)
    pop = Population(small(), seeds, outs)
    for m in pop.members:
        m.out.mkdir(parents=True)
        m.begin(resume=False)
    for u in range(5):
        for m, st in zip(pop.members, pop.update()):
            m.after_update(st, checkpoint=False)
        if u == 3:
            pop.members[1].save_checkpoint()  # seed 1 at update 4
    pop.members[0].save_checkpoint()  # seed 0 at update 5
    for m in pop.members:
        m.log.close()
    summaries = Population(small(), seeds, outs).train(resume=True)
    assert [s["agent_steps"] for s in summaries] == [240, 240]
    for out in outs:
        updates = [int(line.split(",")[0]) for line in (out / "metrics.csv").read_text().splitlines()[1:]]
        assert updates == list(range(1, 13))  # every update logged once (run.log_every=1 below)


def test_population_refuses_what_it_cannot_batch(tmp_path):
    with pytest.raises(ValueError, match="imitation_disc='pre_update'"):
        Population(small("bmil", 0, "loss.grad_clip=model", "loss.imitation_disc=post_update"), [0, 1],
                   population_outs(tmp_path, [0, 1]))
    with pytest.raises(ValueError, match="distinct seeds"):
        Population(small(), [0, 0], population_outs(tmp_path, [0, 0]))
