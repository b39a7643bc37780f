# auto tau c = 2.0 (init 10), delta 0.9, K 1; the paper uses the 100M dataset.
agent: {horizon: 5, discount: 0.99, rho: 0.5, kappa: 0.5, auto_tau: true, dispersion_target: 2.0, tau: 10.0, delta: 0.9, num_proposals: 1}
