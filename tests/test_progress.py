"""The progress display and stopping, in both scripts: what is left to do and the ETA by hand, every update reported
to the bar, and a stop asked for between two updates (the run-level SIGTERM tests are in each script's tests)."""
import math
import os
import re
import signal

import pytest
import torch

from test_learning_mechanics import MODULES, setup


@pytest.fixture
def progress_of():
    """Progress objects of a module; the signal handlers they install are put back afterwards."""
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    made = []

    def make(module, global_step, **kw):
        made.append(module.Progress(module.Args(**kw), global_step))
        return made[-1]

    yield make
    for progress in made:
        progress.bar.close()
    for s, handler in handlers.items():
        signal.signal(s, handler)


@pytest.mark.parametrize("module", MODULES)
def test_work_left_by_hand(module):
    args = module.Args(total_timesteps=1000, learning_starts=100, train_every=50, eval_interval=300)
    # trains at the episode ends after 450, 500, ..., 950 (not after the last step); evaluates after 600 and 900
    assert module.work_left(args, 420, 25) == (580, 11, 2)
    # before --learning-starts: the first training is at 100 itself, then every 50 up to 950
    assert module.work_left(args, 50, 25)[1] == 18
    # --learning-starts inside a window (500 in 480..959): that window trains too, as the SMAX grid's run did 104
    # times in 50000 steps (at the first episode ends from 500, 960, 1440, ..., 49920)
    smax = module.Args(total_timesteps=50000, learning_starts=500, train_every=480)
    assert module.work_left(smax, 0, 64)[1] == 104 and module.work_left(smax, 500, 64)[1] == 103
    # --learning-starts below --train-every: window 0 never trains, the first training is at 480
    assert module.work_left(module.Args(total_timesteps=1000, learning_starts=100, train_every=480), 0, 25)[1] == 2
    # training after every episode of 25 steps: at 100, 125, ..., 975 (36 episode ends), none after the one at 1000
    assert module.work_left(module.Args(total_timesteps=1000, learning_starts=100, train_every=0), 50, 25)[1] == 36
    assert module.work_left(args, 1000, 25) == (0, 0, 0)


@pytest.mark.parametrize("module", MODULES)
def test_eta_counts_training_and_evaluation_time(module, progress_of):
    progress = progress_of(module, 0, total_timesteps=1000, learning_starts=100, train_every=50, eval_interval=300)
    assert progress.eta(420, 25)[1]  # no training iteration timed yet: a lower bound
    progress.start -= 100.0  # 100 s in this launch: 60 s in 3 training iterations, 10 s in 2 evaluations
    progress.seconds = {"train": [60.0, 3], "eval": [10.0, 2]}
    seconds, lower_bound = progress.eta(420, 25)
    env_per_step = (100.0 - 70.0) / 420
    assert not lower_bound and seconds == pytest.approx(580 * env_per_step + 11 * 20.0 + 2 * 5.0, abs=0.5)


@pytest.mark.parametrize("module", MODULES)
def test_every_update_is_reported_and_a_stop_lands_between_two(module, progress_of):
    learner, replay, rng = setup(module, model_epochs=3, imag_epochs=1, ppo_epochs=2, ppo_minibatch_size=5,
                                 cf_batch_size=40, cf_horizon=1)
    texts = []
    learner.phase = texts.append
    learner.train_model(replay, rng)
    learner.train_policy(replay, rng, {})
    a = learner.args  # H * B imagined states (B = start states: batch x sequence length), one rollout per branch
    n, branches = a.imag_horizon * a.imag_batch_size * a.seq_len, len(module.macd_coalitions(2)[0])
    chunks, minibatches = math.ceil(n / (40 // branches)), math.ceil(n / 5)
    noise_chunks = math.ceil(min(a.credit_noise_states, n) / (40 // branches))  # the credit's second estimate
    stage = "imagination 1/1, PPO epoch 2/2"
    assert texts[:3] == [f"model update {k}/3" for k in (1, 2, 3)] and texts[3] == "imagination 1/1"
    assert f"{stage}: credit, chunk {chunks}/{chunks}" in texts
    assert f"imagination 1/1, PPO epoch 1/2: credit noise, chunk {noise_chunks}/{noise_chunks}" in texts
    assert texts[-1] == f"{stage}: PPO update {minibatches}/{minibatches}"
    assert len(texts) == 3 + 1 + 2 * (chunks + minibatches) + noise_chunks
    # a stop asked for after the first model update: the second never runs
    progress = progress_of(module, 0)
    steps_before = learner.wm_opt.state_dict()["state"][0]["step"].item()
    calls = []

    def phase(text):
        calls.append(text)
        if len(calls) == 2:
            progress.stop.append(signal.SIGTERM)
        progress.phase(text)

    learner.phase = phase
    with pytest.raises(module.Stopped):
        learner.train_model(replay, rng)
    assert learner.wm_opt.state_dict()["state"][0]["step"].item() == steps_before + 1


def sigterm_when_shown(proc, shown=rb"model update"):
    """SIGTERM as soon as the bar of the run `proc` (stderr piped) shows what the regular expression `shown`
    matches (by default a model update, that is mid training iteration); returns what it then printed, as
    communicate() does."""
    seen = b""
    while not re.search(shown, seen):
        chunk = os.read(proc.stderr.fileno(), 4096)
        assert chunk, (seen + proc.stderr.read().encode())[-2000:]  # the run ended before it showed that
        seen += chunk
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=600)
    return out, seen.decode(errors="replace") + err
