"""The paper's experiments: Section 5 as data (``paper``), running them (``reproduce``), their claim checks and
``summary.md`` (``claims``), and the gridworld of Section 3 (``table1``)."""
