"""Sequential Monte Carlo machinery and the thesis baselines built on it (PSEM, PGAS)."""
