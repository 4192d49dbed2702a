"""The command-line programs (console commands of pyproject.toml; the repository's train.py and
eval.py call the same functions):

    care-train       care_jax.cli.train.main      (= python train.py)
    care-eval        care_jax.cli.evaluate.main   (= python eval.py)
    care-build-data  care_jax.data.build.main     (= python -m care_jax.data.build)
"""
