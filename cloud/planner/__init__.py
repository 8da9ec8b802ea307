"""The planner: an energy model of its own (:mod:`.energy`), the request it answers
(:mod:`.request`) and a dynamic programme over station x speed x time (:mod:`.dp`)."""
