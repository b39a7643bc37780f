agent: {horizon: 1, discount: 0.99, rho: 0.5, kappa: 0.5, auto_tau: true, dispersion_target: 2.5, tau: 10.0, delta: 0.1, num_proposals: 1}
