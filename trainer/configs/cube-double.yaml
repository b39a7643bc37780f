# Paper Table tab:app-domain (c2) + QAM gamma/rho/h.
agent: {horizon: 5, discount: 0.99, rho: 0.5, kappa: 0.7, tau: 3.0, delta: 0.1, num_proposals: 8}
