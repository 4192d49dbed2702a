"""care_jax: CARE Planner in JAX/Flax with a JAX closed-loop nuPlan-style evaluator."""

__version__ = "0.1.0"
