"""What every handover process shares: messages and their codec, key expressions, the bus,
settings, and (as later issues land) the Panda model, geometry, the grasp taxonomy and the
simulated world. Nothing in here imports a service."""
