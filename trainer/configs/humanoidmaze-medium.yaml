agent: {horizon: 1, discount: 0.995, rho: 0.0, kappa: 0.5, tau: 30.0, delta: 0.1, num_proposals: 4}
