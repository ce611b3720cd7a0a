"""The model of a training run (:func:`agents.train.train`): marked with what
``evaluate`` needs, or loaded from a saved model for fine-tuning (``init``).
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["load_init", "mark_model"]


def load_init(cls, init, venv, mode, residual, seed, device, out, hyper):
    """The model of ``train(init=...)``: ``init`` loaded onto ``venv`` with this run's
    hyperparameters, after checking that it was trained the same way.
    """
    from agents.residual import residual_of
    from agents.shared import mode_of

    p = Path(init)
    if not p.is_file():
        raise ValueError(f"init: no model file {str(init)!r} (give a model.zip or a checkpoint)")
    try:
        probe = cls.load(p, device="cpu")
    except Exception as e:  # noqa: BLE001 - a wrong algorithm or a damaged file
        raise ValueError(f"init: {str(init)!r} does not load as a {cls.__name__} model: {e}") \
            from None
    for what, have, want in (
            ("observation space", probe.observation_space.shape, venv.observation_space.shape),
            ("action space", probe.action_space.shape, venv.action_space.shape),
            ("mode", mode_of(probe, p), mode),
            ("residual nominal", residual_of(probe, p), residual)):
        if have != want:
            raise ValueError(f"init: {str(init)!r} has {what} {have!r}, this run has {want!r} "
                             "(train it with the same scenario, mode, residual and "
                             "observation options)")
    model = cls.load(p, env=venv, device=device, seed=int(seed), verbose=0,
                     tensorboard_log=str(out / "tb"), **hyper)
    model.set_random_seed(int(seed))
    mark_model(model, mode, None)
    if residual is not None:
        from agents.residual import mark_residual

        mark_residual(model, residual)  # (the head is the loaded one: not zeroed again)
    return model


def mark_model(model, mode: str, residual: str | None) -> None:
    """Save on ``model`` what ``evaluate`` needs to run it (its mode; a residual model's
    nominal, with the action head zeroed so training starts at the nominal's behaviour).
    """
    from agents.shared import mark_mode

    mark_mode(model, mode)
    if residual is not None:
        from agents.residual import mark_residual, zero_action_head

        zero_action_head(model)  # start exactly at the nominal's behaviour
        mark_residual(model, residual)  # saved in model.zip (and every checkpoint)
