"""Adapting pretrained models: freezing, LP-FT schedules, prior-sampled skill finetuning."""
__all__ = []
