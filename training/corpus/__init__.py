"""A procedurally generated corpus that teaches the verifier to reason about task descriptions.

Each item pairs a task description (a goal plus constraints or preferences: hazards on a part, the part
to hold, hygiene, contact area, keeping liquid upright, gentle placement) with candidate behaviour
narrations in the simulator's fine-grained style ("The robot grasps the cup by the handle and lifts it
about 8 cm; the cup stays upright."). Every narration comes from structured outcome facts, and every
constraint is a rule over those facts, so the labels are exact.

Generalisation is tested on descriptions the corpus never contains: the paper's (Cup, Fork, Bag) and
held-out phrasings and hazard words of our own (`split="unseen"`). Training items only use the
`train` phrasings; `split="seen"` draws fresh items from those same phrasings.

- vocabulary: the objects, their parts and the words for them;
- outcomes: the structured facts of what a candidate behaviour does, per phase;
- narrations: outcome facts written as the simulator's narrations;
- constraints: each constraint as a rule over outcomes, and the goal's own rule;
- tasks: task descriptions (phrasings, their train/held-out split, sampling) and the paper's tasks;
- items: the choice, judge, contrast and requirement items built from tasks and narrated outcomes."""
