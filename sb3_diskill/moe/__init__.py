"""The Mixture-of-Experts maths: Gaussians, trust-region projections, networks, experts, critics, context
distributions, the mixture (gating by Bayes) and the policies' contract, with the expert and critic updates."""
