"""The diffusion policy head: masked MSE, the epsilon (and sample / v) objective, batched sampling, progress head,
normalisation and the representative sample."""

import pytest
import torch

from aqf.model.policy import (
    ActionNormalizer,
    DiffusionHeadConfig,
    DiffusionPolicyHead,
    masked_mse,
    representative_index,
)

SMALL = dict(cond_dim=32, down_dims=(16, 32), step_embed_dim=16, train_timesteps=20, inference_steps=4)


def test_masked_mse_equals_a_hand_computation():
    pred = torch.tensor([[[1.0, 0.0], [2.0, 2.0], [9.0, 9.0]], [[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]])
    target = torch.zeros(2, 3, 2)
    mask = torch.tensor([[True, True, False], [False, False, False]])
    # sample 0: step errors 0.5 and 4.0, third masked -> 2.25; sample 1: no valid step -> 0
    assert float(masked_mse(pred, target, mask)) == pytest.approx((2.25 + 0.0) / 2)
    mask2 = torch.tensor([[True, False, False], [True, True, True]])
    assert float(masked_mse(pred, target, mask2)) == pytest.approx((0.5 + 0.0) / 2)


def test_loss_is_the_epsilon_mse_of_the_denoiser():
    torch.manual_seed(0)
    h = DiffusionPolicyHead(DiffusionHeadConfig(**SMALL), 8)
    z, a = torch.randn(3, 8), torch.randn(3, 8, 4) * 0.3
    mask = torch.tensor([[True] * 8, [True] * 5 + [False] * 3, [False] * 8])
    noise, t = h.draw_noise(3, torch.Generator().manual_seed(1))
    out = h.loss(z, a, mask, noise=noise, timesteps=t)
    noisy = h.train_scheduler.add_noise(a, noise, t)
    ab = h.train_scheduler.alphas_cumprod[t].view(-1, 1, 1)
    torch.testing.assert_close(noisy, ab.sqrt() * a + (1 - ab).sqrt() * noise)
    eps = h.denoiser(noisy, t, h.projector(z))
    torch.testing.assert_close(out.total, masked_mse(eps, noise, mask))
    assert out.progress is None


@pytest.mark.parametrize("kind", ["sample", "v_prediction"])
def test_loss_regresses_the_configured_target(kind):
    torch.manual_seed(0)
    h = DiffusionPolicyHead(DiffusionHeadConfig(**SMALL, prediction_type=kind), 8)
    z, a = torch.randn(3, 8), torch.randn(3, 8, 4) * 0.3
    mask = torch.ones(3, 8, dtype=torch.bool)
    noise, t = h.draw_noise(3, torch.Generator().manual_seed(1))
    out = h.loss(z, a, mask, noise=noise, timesteps=t)
    ab = h.train_scheduler.alphas_cumprod[t].view(-1, 1, 1)
    want = a if kind == "sample" else ab.sqrt() * noise - (1 - ab).sqrt() * a
    pred = h.denoiser(h.train_scheduler.add_noise(a, noise, t), t, h.projector(z))
    torch.testing.assert_close(out.total, masked_mse(pred, want, mask))


@pytest.mark.parametrize("sampler", ["ddim", "ddpm"])
@pytest.mark.parametrize("kind", ["epsilon", "sample", "v_prediction"])
def test_sampling_reads_the_denoiser_output_as_its_prediction_type(kind, sampler):
    """An oracle denoiser that knows the clean chunk and answers in the configured parametrisation
    leads the sampler to that chunk, whatever the parametrisation."""
    h = DiffusionPolicyHead(DiffusionHeadConfig(**SMALL, prediction_type=kind, sampler=sampler), 8).eval()
    x0 = torch.linspace(-0.8, 0.8, 32).view(1, 8, 4)
    ab_all = h.sample_scheduler.alphas_cumprod

    def oracle(x, t, cond):
        ab = ab_all[t].view(-1, 1, 1)
        eps = (x - ab.sqrt() * x0) / (1 - ab).sqrt()
        return {"epsilon": eps, "sample": x0.expand_as(x), "v_prediction": ab.sqrt() * eps - (1 - ab).sqrt() * x0}[kind]

    out = h.sample(torch.randn(2, 8), 3, torch.Generator().manual_seed(0), denoiser=oracle)
    torch.testing.assert_close(out, x0.expand(2, 3, 8, 4).reshape(2, 3, 8, 4), atol=2e-3, rtol=0)


def test_progress_head_adds_its_weighted_masked_loss():
    torch.manual_seed(0)
    h = DiffusionPolicyHead(DiffusionHeadConfig(**SMALL, progress_weight=0.5), 8)
    z, a, prog = torch.randn(2, 8), torch.randn(2, 8, 4), torch.rand(2, 8)
    mask = torch.ones(2, 8, dtype=torch.bool)
    noise, t = h.draw_noise(2, torch.Generator().manual_seed(0))
    out = h.loss(z, a, mask, prog, noise=noise, timesteps=t)
    want = masked_mse(torch.sigmoid(h.progress_head(h.projector(z))), prog, mask)
    torch.testing.assert_close(out.total, out.action + 0.5 * want)
    assert h.predict_progress(z).shape == (2, 8)


@pytest.mark.parametrize("sampler", ["ddim", "ddpm"])
def test_sampling_draws_n_trajectories_in_one_batched_call(sampler):
    torch.manual_seed(0)
    h = DiffusionPolicyHead(DiffusionHeadConfig(**SMALL, sampler=sampler), 8).eval()
    calls = []
    h.denoiser.register_forward_hook(lambda m, args, out: calls.append(args[0].shape[0]))
    z = torch.randn(3, 8)
    s = h.sample(z, 8, torch.Generator().manual_seed(0))
    assert s.shape == (3, 8, 8, 4)
    assert calls == [24] * 4  # inference_steps calls over B * N rows
    torch.testing.assert_close(h.sample(z, 8, torch.Generator().manual_seed(0)), s)  # seeded
    assert not torch.allclose(h.sample(z, 8, torch.Generator().manual_seed(1)), s)
    calls.clear()
    h.sample(z[:1], 2, torch.Generator().manual_seed(0), steps=20)  # the full chain
    assert len(calls) == 20


def test_normalizer_round_trip_and_unit_headings():
    n = ActionNormalizer(2.0)
    a = torch.tensor([[[1.0, -0.5, 0.6, 0.8]]])
    assert n.normalize(a)[0, 0, :2].tolist() == [0.5, -0.25]
    torch.testing.assert_close(n.unnormalize(n.normalize(a)), a)
    out = n.unnormalize(torch.tensor([[[0.0, 0.0, 3.0, 4.0], [0.0, 0.0, 0.0, 0.0]]]))
    torch.testing.assert_close(out[0, :, 2:], torch.tensor([[0.6, 0.8], [1.0, 0.0]]))


def test_representative_is_the_medoid():
    base = torch.zeros(1, 5, 8, 4)
    for i, y in enumerate([1.0, 0.1, 0.0, -0.1, -0.2]):  # a far-left outlier and a cluster around 0
        base[0, i, :, 1] = y
    assert representative_index(base).tolist() == [2]
    mask = torch.zeros(1, 8, dtype=torch.bool)
    mask[0, :2] = True
    base[0, 0, 2:, 1] = -50.0  # masked steps do not count
    assert representative_index(base, mask).tolist() == [2]


def test_bad_head_settings_are_refused():
    from aqf.errors import ConfigError

    with pytest.raises(ConfigError, match="sampler"):
        DiffusionHeadConfig(sampler="euler")
    with pytest.raises(ConfigError, match="inference_steps"):
        DiffusionHeadConfig(train_timesteps=10, inference_steps=20)
    with pytest.raises(ConfigError, match="prediction_type 'x0'"):
        DiffusionHeadConfig(prediction_type="x0")
    with pytest.raises(ConfigError, match="divisible"):
        DiffusionHeadConfig(horizon=6, down_dims=(8, 16, 32))


def test_the_matmul_transposed_convolution_equals_torchs_and_trains_through_torchs():
    from aqf.model.policy.denoiser import ConvTranspose1d

    torch.manual_seed(0)
    for kw in (
        {"kernel_size": 4, "stride": 2, "padding": 1},  # the U-Net's upsampling
        {"kernel_size": 3, "stride": 1, "padding": 1},
        {"kernel_size": 4, "stride": 2, "padding": 0, "bias": False},
    ):
        c = ConvTranspose1d(5, 7, matmul_below=64, **kw)
        ref = torch.nn.ConvTranspose1d(5, 7, **kw)
        ref.load_state_dict(c.state_dict())  # same parameters and keys
        for L in (1, 2, 5):
            x = torch.randn(3, 5, L)
            with torch.no_grad():
                got, want = c(x), ref(x)
            assert got.shape == want.shape
            assert torch.allclose(got, want, atol=1e-6), (kw, L)
        x = torch.randn(3, 5, 4, requires_grad=True)
        c(x).sum().backward()  # gradients on: torch's kernel
        assert x.grad is not None and c.weight.grad is not None
    with torch.no_grad():  # an explicit output size is torch's business
        c = ConvTranspose1d(5, 7, 4, stride=2, padding=1, matmul_below=64)
        assert c(torch.randn(1, 5, 3), output_size=[7]).shape == (1, 7, 7)


def test_small_gradient_free_batches_take_the_matmul_convolution_with_the_same_result():
    from aqf.model.policy.denoiser import Conv1d

    torch.manual_seed(0)
    head = DiffusionPolicyHead(
        DiffusionHeadConfig(cond_dim=16, down_dims=(8, 16), step_embed_dim=8, train_timesteps=20, inference_steps=4),
        d_z=12,
    ).eval()
    convs = [m for m in head.denoiser.modules() if isinstance(m, Conv1d)]
    assert convs and all(m.matmul_below == 32 for m in convs)
    calls = {"conv": 0}
    orig = torch.nn.Conv1d.forward  # counts the calls that reach torch's kernels
    z, noise = torch.randn(2, 12), torch.randn(2, 3, 8, 4)
    torch.nn.Conv1d.forward = lambda self, x: (calls.__setitem__("conv", calls["conv"] + 1), orig(self, x))[1]
    try:
        fast = head.sample(z, 3, noise=noise)  # 6 rows < 32: the matmul path
        assert calls["conv"] == 0
        for m in convs:
            m.matmul_below = 0
        ref = head.sample(z, 3, noise=noise)  # torch's kernels
        assert calls["conv"] == 4 * len(convs)
    finally:
        torch.nn.Conv1d.forward = orig
    assert torch.allclose(fast, ref, atol=1e-5)
    # strided, 1x1 and bias-free convolutions agree too; gradients always take torch's kernels
    for kw in (
        {"kernel_size": 3, "stride": 2, "padding": 1},
        {"kernel_size": 1},
        {"kernel_size": 3, "padding": 1, "bias": False},
    ):
        c = Conv1d(5, 7, matmul_below=64, **kw)
        x = torch.randn(4, 5, 8)
        with torch.no_grad():
            got = c(x)
        torch.testing.assert_close(
            got, torch.nn.functional.conv1d(x, c.weight, c.bias, c.stride, c.padding), atol=1e-5, rtol=1e-5
        )
    x.requires_grad_(True)
    c(x).sum().backward()
    assert x.grad is not None
    with pytest.raises(Exception, match="matmul_conv_below"):
        DiffusionHeadConfig(matmul_conv_below=-1)
