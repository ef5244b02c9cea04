"""The project's command-line entry points, one script per task (see the README's layout map).

Each script is run by path (`python experiments/evaluate.py ...`) or, once the package is installed
(`pip install -e .`), as a console command (`srcp-evaluate ...`, pyproject's [project.scripts]) or
`python -m experiments.evaluate`. This is a package only so that those commands can name the
scripts; the library (`srcp_jax`) never imports from here. The scripts find `models/`, `results/`
and `data/` from the repository, so install it editable, as the README does.
"""
