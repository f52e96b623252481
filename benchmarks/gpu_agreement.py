"""CPU against GPU on the same inputs and the same random numbers: one world-model loss and one Eq. 9 advantage
computation of each script, at the scripts' default network sizes, on the known-answer tasks (so that no simulator
is needed). Prints the differences and exits with status 1 where they exceed what fp32 rounding explains.

    python benchmarks/gpu_agreement.py            # on a machine with a GPU
    python benchmarks/gpu_agreement.py --dry-run  # the same steps, CPU against CPU, at tiny sizes

Random numbers: the scripts draw theirs with torch.rand, rand_like, randn, randn_like and randperm; here each of
these draws on the CPU from one generator and moves the numbers to the asked device, so both devices consume the
same stream. Latent samples are discrete (a class per group), so a rounding difference can flip one in a
rollout and change that rollout's return: the advantages are compared by their median difference and their
correlation, and the count of those that differ by more than 1e-3 of their std is printed.
"""
import copy
import os
import sys
from contextlib import contextmanager
from dataclasses import replace

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import macd_mamujoco  # noqa: E402
import macd_smac  # noqa: E402
from time_iteration import fill_replay  # noqa: E402

RANDOM = ("rand", "randn", "rand_like", "randn_like", "randperm")


@contextmanager
def cpu_random_numbers(seed: int):
    """torch's random functions used by the scripts draw on the CPU from one generator, then move to the device."""
    generator, originals = torch.Generator().manual_seed(seed), {name: getattr(torch, name) for name in RANDOM}

    def drawn(name):
        def draw(*args, device=None, dtype=None, **kw):
            if name.endswith("_like"):
                like, args = args[0], (args[0].shape,)
                device, dtype = device or like.device, dtype or like.dtype
            base = originals[name.removesuffix("_like")]
            return base(*args, generator=generator, **({"dtype": dtype} if dtype else {}), **kw).to(device or "cpu")
        return draw

    for name in RANDOM:
        setattr(torch, name, drawn(name))
    try:
        yield
    finally:
        for name, fn in originals.items():
            setattr(torch, name, fn)


def compare(name: str, macd, args, env, device) -> bool:
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    replay, _ = fill_replay(macd, args, env, rng)
    cpu = macd.Learner(args, env, torch.device("cpu"))
    other = macd.Learner(args, env, device)
    other.load_state_dict(copy.deepcopy(cpu.state_dict()))
    batch = replay.sample(rng, args.model_batch_size, args.seq_len, "cpu")
    losses = {}
    for learner in (cpu, other):
        with cpu_random_numbers(1):
            losses[learner] = learner.wm.loss({k: v.to(learner.device) for k, v in batch.items()}, args)[1]
    worst = max(abs(losses[cpu][k].item() - losses[other][k].item()) / max(1e-6, abs(losses[cpu][k].item()))
                for k in losses[cpu])
    print(f"{name}: world-model loss terms, largest relative difference {worst:.2e}")
    with cpu_random_numbers(2):
        d = cpu.imagination_batch(replay, rng)
    adv = {}
    for learner in (cpu, other):
        with cpu_random_numbers(3):
            adv[learner] = learner.advantages({k: v.to(learner.device) for k, v in d.items()})[0].cpu().flatten()
    diff = (adv[other] - adv[cpu]).abs() / adv[cpu].std()
    corr = torch.corrcoef(torch.stack([adv[cpu], adv[other]]))[0, 1].item()
    print(f"{name}: {len(diff)} advantages, median difference {diff.median():.2e} of their std, correlation "
          f"{corr:.6f}, {(diff > 1e-3).sum().item()} differ by more than 1e-3 of the std")
    return worst < 1e-3 and diff.median() < 1e-4 and corr > 0.99


def main(dry_run: bool) -> int:
    device = torch.device("cpu" if dry_run else "cuda")
    if not dry_run and not torch.cuda.is_available():
        sys.exit("error: torch sees no GPU (use --dry-run for the CPU against itself)")
    torch.backends.cuda.matmul.allow_tf32 = False  # fp32 matrix products on the GPU, as on the CPU
    tiny = dict(hidden_dim=32, deter_dim=32, stoch_groups=4, stoch_classes=4, heads=2, ff_dim=64, seq_len=10,
                model_batch_size=4, imag_batch_size=2) if dry_run else dict(imag_batch_size=1)
    print(f"CPU against {device} ({torch.cuda.get_device_name() if device.type == 'cuda' else 'dry run'}), "
          f"torch {torch.__version__}")
    ok = True
    for name, macd, env in (("macd_mamujoco", macd_mamujoco, macd_mamujoco.make_env("Targets", "4x2", 0, None)),
                            ("macd_smac", macd_smac, macd_smac.make_env("4x5", "targets", 0))):
        args = replace(macd.Args(**tiny), learning_starts=200)
        ok &= compare(name, macd, args, env, device)
    print("agreement: " + ("within fp32 rounding" if ok else "NOT within fp32 rounding"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main("--dry-run" in sys.argv[1:]))
