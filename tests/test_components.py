"""The algorithm's pieces in isolation: VAE, k-means goal space, novelty, competence/LP, success rule."""

import numpy as np
import pytest
import torch

import gsf_ppo_cartpole as gsf


# --- beta-VAE ------------------------------------------------------------------------------------
@pytest.mark.parametrize("channels", [3, 4])
def test_pixel_vae_shapes(channels):
    vae = gsf.PixelVAE(channels, 32)
    x = torch.rand(5, channels, 64, 64)
    mu, logvar = vae.encode(x)
    assert mu.shape == (5, 32) and logvar.shape == (5, 32)
    recon = vae.decode(mu)
    assert recon.shape == x.shape and recon.min() >= 0 and recon.max() <= 1


def test_state_vae_shapes():
    vae = gsf.StateVAE(5, 32)
    mu, logvar = vae.encode(torch.randn(7, 5))
    assert mu.shape == logvar.shape == (7, 32)
    assert vae.decode(mu).shape == (7, 5)


@pytest.mark.parametrize("kind", ["pixels", "state"])
def test_vae_loss_falls_on_a_fixed_batch(kind):
    torch.manual_seed(0)
    if kind == "pixels":
        # structured frames (a bright square at a different place in each) that a VAE can learn
        x = torch.full((16, 3, 64, 64), 0.1)
        for i in range(16):
            r, c = 4 * (i % 4) + 8, 4 * (i // 4) + 8
            x[i, :, r : r + 24, c : c + 24] = 0.9
        vae = gsf.PixelVAE(3, 32)
    else:
        vae, x = gsf.StateVAE(5, 32), torch.randn(16, 5)
    optimizer = torch.optim.Adam(vae.parameters(), lr=1e-3)
    losses = []
    for _ in range(40):
        loss, _, _ = gsf.vae_loss(vae, x, beta=4.0)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert np.mean(losses[-5:]) < 0.9 * np.mean(losses[:5])


def test_kl_term_is_scaled_by_beta():
    torch.manual_seed(0)
    vae = gsf.StateVAE(5, 8).double()  # double: the difference of two large losses stays exact
    x = torch.randn(10, 5, dtype=torch.float64)
    results = {}
    for beta in (0.0, 1.0, 4.0):
        torch.manual_seed(1)  # same reparameterisation noise for each beta
        results[beta] = gsf.vae_loss(vae, x, beta)
    (loss0, recon0, kl0), (loss1, _, kl1), (loss4, _, kl4) = results[0.0], results[1.0], results[4.0]
    assert kl0.item() > 0
    assert loss0.item() == pytest.approx(recon0.item())
    assert (loss4 - loss0).item() == pytest.approx(4 * kl4.item(), rel=1e-5)
    assert (loss1 - loss0).item() == pytest.approx(kl1.item(), rel=1e-5)


def test_kl_is_zero_for_the_prior():
    class Prior(torch.nn.Module):
        def encode(self, x):
            return torch.zeros(len(x), 4), torch.zeros(len(x), 4)

        def reconstruction_loss(self, z, x, pixel_weight=None):
            return torch.zeros(len(x))

    _, _, kl = gsf.vae_loss(Prior(), torch.zeros(3, 2), beta=4.0)
    assert kl.item() == pytest.approx(0.0, abs=1e-7)


def moving_dot_frames(n=64, seed=0):
    """Frames of a static two-tone background with a 3x3 dot at a random place: a stand-in for
    cartpole's pole, a few pixels of 4,096 that carry the state."""
    g = torch.Generator().manual_seed(seed)
    x = torch.full((n, 3, 64, 64), 0.3)
    x[:, :, 40:] = 0.6
    where = torch.randint(4, 57, (n, 2), generator=g)
    for i, (r, c) in enumerate(where.tolist()):
        x[i, :, r : r + 3, c : c + 3] = 1.0
    return x


def test_foreground_weight_is_one_on_the_background_and_grows_with_the_difference():
    x = moving_dot_frames(8)
    mean_frame = x.mean(0)
    weight = gsf.foreground_weight(x, mean_frame, strength=10.0)
    assert weight.shape == (8, 1, 64, 64)
    background = (x - mean_frame).abs().amax(dim=(0, 1)) < 1e-6  # pixels no dot ever touches
    assert background.any() and torch.allclose(weight[:, 0][:, background], torch.ones(1))
    dot = x[0, 0] == 1.0
    assert (weight[0, 0][dot] > 1 + 10.0 * 0.3).all()  # the dot differs from the mean frame by 0.35-0.6
    assert torch.equal(gsf.foreground_weight(x, mean_frame, strength=0.0), torch.ones_like(weight))


def test_pixel_weight_of_ones_is_the_plain_loss():
    torch.manual_seed(0)
    vae, x = gsf.PixelVAE(3, 8), torch.rand(4, 3, 64, 64)
    torch.manual_seed(1)
    plain = gsf.vae_loss(vae, x, 4.0)
    torch.manual_seed(1)
    weighted = gsf.vae_loss(vae, x, 4.0, torch.ones(4, 1, 64, 64))
    torch.manual_seed(1)
    doubled = gsf.vae_loss(vae, x, 4.0, torch.full((4, 1, 64, 64), 2.0))
    assert torch.equal(plain[1], weighted[1]) and torch.equal(plain[2], weighted[2])
    assert doubled[1].item() == pytest.approx(2 * plain[1].item(), rel=1e-5)


def test_vae_loss_without_sampling_draws_no_random_numbers():
    torch.manual_seed(0)
    vae, x = gsf.StateVAE(5, 8), torch.randn(6, 5)
    state = torch.get_rng_state()
    first, second = gsf.vae_loss(vae, x, 4.0, sample=False), gsf.vae_loss(vae, x, 4.0, sample=False)
    assert torch.equal(torch.get_rng_state(), state)
    assert all(torch.equal(a, b) for a, b in zip(first, second))
    gsf.vae_loss(vae, x, 4.0)  # the training loss samples z
    assert not torch.equal(torch.get_rng_state(), state)


def test_frame_buffer_mean_is_the_mean_of_what_it_holds():
    rng = np.random.default_rng(0)
    buffer = gsf.FrameBuffer(5, (3, 4, 4), np.uint8)
    for n in (2, 2, 3, 4):  # 11 frames into 5 slots: the sum must forget what is overwritten
        buffer.add(rng.integers(0, 256, (n, 3, 4, 4), dtype=np.uint8), np.zeros(n))
        assert np.allclose(buffer.mean_obs(), buffer.obs[: buffer.size].mean(axis=0))
    restored = gsf.FrameBuffer(5, (3, 4, 4), np.uint8)
    restored.load_state_dict(buffer.state_dict())
    assert np.allclose(restored.mean_obs(), buffer.mean_obs())


# --- k-means goal space --------------------------------------------------------------------------
def planted_blobs(seed=0, k=5, per=200, dim=8, spread=0.1):
    g = torch.Generator().manual_seed(seed)
    centres = torch.randn(k, dim, generator=g) * 5
    points = torch.cat([c + spread * torch.randn(per, dim, generator=g) for c in centres])
    return centres, points


def test_kmeans_recovers_planted_blobs():
    centres, points = planted_blobs()
    space = gsf.GoalSpace(5, 8)
    labels = space.refresh(points, torch.zeros(len(points)), iters=25, generator=torch.Generator().manual_seed(0))
    # every planted centre has a centroid within the blob's spread
    nearest = torch.cdist(centres, space.centroids).min(1).values
    assert nearest.max() < 0.1
    # every blob is one cluster
    for b in range(5):
        assert len(labels[b * 200 : (b + 1) * 200].unique()) == 1
    # reach radius is the median member distance: ~ spread * sqrt(dim)
    assert torch.all((space.radius > 0.1) & (space.radius < 0.5))


def test_warm_started_refresh_keeps_goal_identities():
    centres, points = planted_blobs(seed=1)
    space = gsf.GoalSpace(5, 8)
    space.refresh(points, torch.zeros(len(points)), 25, torch.Generator().manual_seed(0))
    before = space.centroids.clone()
    # The data drifts a little and arrives in another order: goal i must stay goal i.
    perm = torch.randperm(len(points), generator=torch.Generator().manual_seed(2))
    drifted = points[perm] + 0.2
    space.refresh(drifted, torch.zeros(len(points)), 25, torch.Generator().manual_seed(3))
    assert torch.equal(torch.cdist(space.centroids, before).argmin(1), torch.arange(5))
    assert (space.centroids - before).norm(dim=1).max() < 1.0


def test_task_goal_is_the_cluster_with_highest_task_reward():
    centres, points = planted_blobs(seed=4)
    rewards = torch.zeros(len(points))
    rewards[600:800] = 1.0  # blob 3 is where the task pays
    space = gsf.GoalSpace(5, 8)
    space.refresh(points, rewards, 25, torch.Generator().manual_seed(0))
    assert torch.cdist(space.centroids[space.task_goal][None], centres).argmin().item() == 3


# --- novelty ---------------------------------------------------------------------------------------
def test_far_point_is_more_novel_than_near_point():
    memory = gsf.NoveltyMemory(capacity=500, latent_dim=4, k=5)
    memory.add(torch.randn(400, 4, generator=torch.Generator().manual_seed(0)))
    near, far = torch.zeros(1, 4), torch.full((1, 4), 6.0)
    n_near, n_far = memory.novelty(near).item(), memory.novelty(far).item()
    assert n_far > 3 * n_near


def test_novelty_memory_is_fifo():
    memory = gsf.NoveltyMemory(capacity=10, latent_dim=2, k=1)
    memory.add(torch.zeros(10, 2))
    memory.add(torch.full((10, 2), 5.0))  # pushes out every zero
    assert memory.size == 10
    assert memory.novelty(torch.zeros(1, 2)).item() == pytest.approx(np.sqrt(50))


# --- competence and learning progress (eq. 4.5-4.6) ----------------------------------------------
def test_competence_is_success_fraction_over_window():
    tracker = gsf.CompetenceTracker(num_goals=2, window=4)
    for outcome in [1, 0, 1, 1]:
        tracker.record(0, bool(outcome))
    assert tracker.competence(0) == pytest.approx(0.75)
    assert tracker.competence(1) == 0.0
    assert tracker.learning_progress(0) == 0.0  # needs two windows


def test_learning_progress_is_absolute_change_between_windows():
    tracker = gsf.CompetenceTracker(num_goals=3, window=4)
    for outcome in [0, 0, 0, 1] + [1, 1, 1, 0]:  # improving: 0.25 -> 0.75
        tracker.record(0, bool(outcome))
    for outcome in [1, 1, 1, 1] + [0, 1, 0, 0]:  # getting worse: 1.0 -> 0.25
        tracker.record(1, bool(outcome))
    for outcome in [1, 0] * 4:  # flat: 0.5 -> 0.5
        tracker.record(2, bool(outcome))
    np.testing.assert_allclose(tracker.all_lp(), [0.5, 0.75, 0.0])
    # the window slides: two more successes at goal 0 -> windows [0,1,1,1] and [1,0,1,1]
    tracker.record(0, True)
    tracker.record(0, True)
    assert tracker.learning_progress(0) == pytest.approx(0.0)


def test_goal_sampling_follows_learning_progress():
    tracker = gsf.CompetenceTracker(num_goals=4, window=2)
    rng = np.random.default_rng(0)
    uniform = np.bincount(tracker.sample_goals(4000, 0.2, rng), minlength=4) / 4000
    np.testing.assert_allclose(uniform, 0.25, atol=0.03)
    for outcome in [0, 0, 1, 1]:
        tracker.record(2, bool(outcome))  # only goal 2 shows progress
    freq = np.bincount(tracker.sample_goals(4000, 0.2, rng), minlength=4) / 4000
    np.testing.assert_allclose(freq, [0.05, 0.05, 0.85, 0.05], atol=0.03)


# --- success rule (eq. 4.13) ----------------------------------------------------------------------
def make_args(**kw):
    return gsf.Args(**kw)


def test_success_rule_on_pole_angle_traces():
    args = make_args()
    hanging = np.full(1000, np.pi)
    assert not gsf.episode_success({'pole_angle': hanging}, args)
    swing_up = np.concatenate([np.linspace(np.pi, 0.0, 300), np.zeros(700)])
    assert gsf.episode_success({'pole_angle': swing_up}, args)
    # 99 consecutive upright steps, then a wobble, repeatedly: never 100 in a row
    wobble = np.tile(np.concatenate([np.zeros(99), [0.5]]), 10)
    assert not gsf.episode_success({'pole_angle': wobble}, args)
    exactly = np.concatenate([np.full(450, 2.0), np.full(100, -0.25), np.full(450, 2.0)])
    assert gsf.episode_success({'pole_angle': exactly}, args)
    # the tolerance is on |theta|: negative angles count the same as positive ones
    assert not gsf.episode_success({'pole_angle': np.full(1000, -0.3)}, args)
    assert gsf.episode_success({'pole_angle': np.full(1000, -0.3)}, make_args(success_angle=0.31))
    assert not gsf.episode_success({'pole_angle': exactly}, make_args(success_steps=101))


def test_longest_run():
    assert gsf.longest_run(np.array([1, 1, 0, 1, 1, 1, 0], bool)) == 3
    assert gsf.longest_run(np.zeros(5, bool)) == 0


def test_latent_probe_sees_what_the_latent_carries_and_nothing_else():
    # A pole swinging at a different speed in each env: (cos, sin) of its angle as the targets.
    T, N = 128, 4
    angle = torch.arange(T, dtype=torch.float64)[:, None] * torch.tensor([0.05, 0.11, -0.07, 0.13]) + torch.arange(N)
    targets = torch.stack([angle.cos(), angle.sin()], dim=-1).numpy()
    noise = torch.randn(T, N, 32, generator=torch.Generator().manual_seed(0))
    # carries the pole: two latent dims are linear in (cos, sin), the rest is noise
    carries = torch.cat([torch.as_tensor(targets) * 2.0 + 0.5, noise[..., 2:]], dim=-1)
    assert gsf.linear_probe_r2(carries.float(), targets) > 0.95
    # pure noise: nothing to recover on the held-out blocks
    assert gsf.linear_probe_r2(noise.float(), targets) < 0.2
    # a short rollout (64 decisions for 33 weights): scored on the rows it was fitted to, noise would
    # look nearly perfect; scored on held-out blocks it must not
    assert gsf.linear_probe_r2(noise[:32, :2].float(), targets[:32, :2]) < 0.2
