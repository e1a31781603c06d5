"""The fast forms of single steps of the update, each tested against its plain form: a cond that stays a
cond under vmap (``vmap_cond``), sums in blocks (``blocked_sum``), the minibatch permutation
(``fast_permutation``), the truncation bootstrap (``next_values``) and the mask conventions (``masks``)."""
