"""The agents that act on grids: explorers (learned PPO and the fixed baselines) and
discriminators (CNN, ICP against the object meshes, the exact Bayes posterior), and the part
of the episode loop that the actor and the evaluation share (`judging`: judge each env's grid only
when its view changed, end on confidence above the threshold or truncation).

Its modules, one job each:

    explorers            make_explorer: an explorer by name (its class imported on first use)
    explorer_base        the Explorer base class and the neighbour helpers
    scripted_explorers   random, not-go-back and the edge follower
    info_gain_explorer   info-gain, over any discriminator or the Bayes posterior
    ppo_explorer         the learned policy network's moves
    discriminators       the Discriminator protocol, the CNN, make_discriminator
    icp                  the ICP discriminator: alignment, decisions, pose
    icp_model            the curve ICP aligns to and its table of tangent lines
    bayes                the Bayes discriminator: the posterior, its queries for info-gain, pose
    bayes_maps           the hypothesis grid and its predicted contact maps, cached
    bayes_refinement     the posterior refined on continuous poses
    bayes_against_pybullet  the Bayes model measured against PyBullet (maps, contact curve)
    contact_geometry     which cells a finger touches with a polygon at a pose
    judging              the episode loop's judging and end rule

May import: `common.config`, `common.registry` (which names its explorer classes and
discriminator builders), `common.sim`, `common.nets` and modules of this room.
"""
