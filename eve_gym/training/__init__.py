"""Training a chunk policy: demonstrations (``demos``), their windows (``dataset``), the loop and its model card
(``train``), and the unsteered closed-loop evaluation the card reports (``rollout``).

``eve-demos`` and ``eve-train`` (:mod:`eve_gym.cli.demos`, :mod:`eve_gym.cli.train`) run it. Loading a trained
checkpoint needs none of it (:mod:`eve_gym.policies.factory`). Nothing is imported here.
"""
