import jax
import jax.numpy as jnp
import numpy as np

from powerkit.worldmodels import train as wm_train
from powerkit.worldmodels.member import predict_member
from powerkit.worldmodels.mlp import apply_grouped, apply_layers


def test_vmapped_training_matches_each_member_trained_alone(patience_run):
    """A member trained alone equals the same member in the vmapped ensemble, stopping step included."""
    # Member i depends only on its own keys: trained alone it has the same kept params, the same
    # validation curve while it trains, and stops at the same step as inside the vmapped ensemble (early
    # stopping is per member).
    run = patience_run
    summary, hist = run.summary, run.history
    assert len(set(summary["steps"])) > 1, summary  # the members stop at different steps (by patience)
    for i in range(3):
        alone, hist_i, summary_i = wm_train.train_members(
            run.member, run.cfg, run.train, run.val, run.example, run.init_keys[i : i + 1], run.data_keys[i : i + 1]
        )
        for layer_t, layer_a in zip(run.kept.layers, alone.layers):
            np.testing.assert_allclose(layer_t["w"][i], layer_a["w"][0], rtol=1e-4, atol=1e-5)
        assert {k: v[0] for k, v in summary_i.items()} == {k: v[i] for k, v in summary.items()}
        # Alone it stops when it stops; inside the ensemble the rows go on until all have.
        assert hist_i[-1]["step"] == summary["steps"][i]
        np.testing.assert_allclose([r["val_loss"][0] for r in hist_i],
                                   [r["val_loss"][i] for r in hist[: len(hist_i)]], rtol=1e-3)


def test_members_differ_in_params_and_predictions(trained_ensemble, random_cartpole_data):
    layers = trained_ensemble.params.layers
    w = np.asarray(layers[0]["w"])
    assert not np.allclose(w[0], w[1]) and not np.allclose(w[1], w[2])
    obs = jnp.asarray(random_cartpole_data.obs[:256])
    act = jnp.asarray(random_cartpole_data.action[:256])
    preds = [np.asarray(predict_member(trained_ensemble.member, trained_ensemble.params, m, obs, act)[0])
             for m in range(3)]
    assert np.abs(preds[0] - preds[1]).max() > 1e-6
    assert np.abs(preds[1] - preds[2]).max() > 1e-6


def test_trained_ensemble_predicts_held_out_transitions(trained_ensemble, cartpole_env):
    """Fresh transitions the models never saw (another key): small error, same terminations."""
    from powerkit.data.curation import collect
    from tests.conftest import UniformPolicy

    rows = jax.device_get(collect(cartpole_env, UniformPolicy(cartpole_env), None, jax.random.PRNGKey(99), 32, 64))
    obs, act = rows["obs"].reshape(-1, 4), rows["action"].reshape(-1)
    true_next, terminated = rows["next_obs"].reshape(-1, 4), rows["terminated"].reshape(-1)
    true_delta = true_next - obs
    for m in range(trained_ensemble.members):
        pred_next, reward = predict_member(trained_ensemble.member, trained_ensemble.params, m, obs, act)
        err = np.asarray(pred_next) - true_next
        # Relative to how much the state moves in one step.
        nmse = (err**2).mean(0) / true_delta.var(0)
        assert nmse.max() < 0.02, nmse
        np.testing.assert_allclose(np.asarray(reward), 1.0, atol=0.05)
        agree = np.asarray(cartpole_env.termination_fn(pred_next)) == terminated
        assert agree.mean() > 0.97


def test_recorded_losses_are_per_member_and_finite(trained_ensemble):
    """History rows are per measurement up to the cap, with per-member losses; the cap stopped the fixture."""
    # The history has one row per validation measurement (every whole epoch here) up to the cap, each with
    # per-member losses; the cap stopped every member of this fixture.
    hist, training = trained_ensemble.history, trained_ensemble.training
    epoch = hist[0]["step"]  # eval_every 140 = one epoch of ~140 minibatches of 128
    assert 130 <= epoch <= 150
    assert [r["step"] for r in hist] == [epoch * (i + 1) for i in range(len(hist))]
    assert hist[-2]["step"] < 840 <= hist[-1]["step"]  # stopped at the first measurement past the cap
    assert all(len(r["train_minibatch_loss"]) == 3 and len(r["val_loss"]) == 3 for r in hist)
    assert training["stop_reason"] == ["cap"] * 3 and training["steps"] == [hist[-1]["step"]] * 3
    assert training["diverged"] == [False] * 3
    assert len(trained_ensemble.train_loss) == 3 and len(trained_ensemble.val_loss) == 3
    assert np.isfinite(trained_ensemble.val_loss).all()
    # Training reduces the loss.
    first, last = hist[0]["val_loss"], hist[-1]["val_loss"]
    assert np.mean(last) < np.mean(first)


def test_grouped_apply_matches_per_member_apply(trained_ensemble):
    member, layers = trained_ensemble.member, trained_ensemble.params.layers
    x = jax.random.normal(jax.random.PRNGKey(0), (3, 5, member.in_dim))
    grouped = apply_grouped(member, layers, x)
    for m in range(3):
        one = jax.tree.map(lambda p: p[m], layers)
        np.testing.assert_allclose(grouped[m], apply_layers(member, one, x[m]), rtol=1e-5, atol=1e-5)


def test_every_leaf_is_stacked_per_member_with_the_normalisers_copied(trained_ensemble):
    params, member = trained_ensemble.params, trained_ensemble.member
    assert all(leaf.shape[0] == 3 for leaf in jax.tree.leaves(params))
    # Fitted once on the training split: the same statistics in every member (routing relies on it).
    for norm in (params.inputs, params.targets):
        for leaf in norm:
            np.testing.assert_array_equal(leaf[0], leaf[1])
            np.testing.assert_array_equal(leaf[0], leaf[2])
    assert type(member).from_json(member.to_json()) == member
