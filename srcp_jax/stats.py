"""Across-seed statistics shared by the results tables (`srcp_jax.eval_jobs`) and the learning
curves (`srcp_jax.training.run_log`); standard library only, so either imports it cheaply."""

# Student's t quantile t_{0.975, dof} for the 95% CI half-width over seeds; dof beyond the
# table falls back to the normal 1.96.
T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262}
