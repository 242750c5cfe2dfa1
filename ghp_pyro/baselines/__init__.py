"""Baselines the GHP-MDP paper compares against (Perez, Such, Karaletsos, AAAI 2020, Section 5).

- :mod:`ghp_pyro.baselines.pearl`: PEARL (Rakelly et al., ICML 2019), model-free off-policy
  meta-RL with a probabilistic context encoder, and PEARL-N, the same trained on the ``wide``
  task set.
"""
