agent: {horizon: 5, discount: 0.99, rho: 0.5, kappa: 0.5, tau: 3.0, delta: 0.1, num_proposals: 4}
