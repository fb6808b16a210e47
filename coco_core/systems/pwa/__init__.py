"""A piecewise-affine system under hybrid MPC, stated in cvxpy for the front door
(:mod:`coco_core.cvx`): the two-mode rotating system of Bemporad and Morari's MLD paper
("Control of systems integrating logic, dynamics, and constraints", Automatica 1999)."""
