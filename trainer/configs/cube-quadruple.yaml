# auto tau with c = 15, initialised at 30 (App. autotau); kappa 0.7; paper uses the 100M dataset.
agent: {horizon: 5, discount: 0.99, rho: 0.5, kappa: 0.7, auto_tau: true, dispersion_target: 15.0, tau: 30.0, delta: 0.1, num_proposals: 4}
