"""Algorithm 1 of the paper and its parts: the update (``update``), the rollout, the advantage estimators,
the reward heads, the CPO trust-region step, the value fits, the networks, the policy distributions, the
observation normaliser, evaluation, and CPO's and MCPO's estimators chosen once (``estimators``)."""
