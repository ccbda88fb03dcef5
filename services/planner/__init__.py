"""Motion planning for the Panda: IK, collisions, the ten grasp candidates, RRT-Connect, time parameterization; a queryable PlanRequest -> PlanResult."""
