"""``python -m sb3_ersac.train``: rl-zoo3's ``train`` with sb3-ersac's algorithms registered explicitly.

Same arguments as ``python -m rl_zoo3.train`` (which works too once sb3-ersac is installed), e.g.::

    python -m sb3_ersac.train --algo ersac --env Hopper-v5 --seed 0 --eval-freq 5000 --eval-episodes 10

Without ``--conf-file``, ``ersac`` (and ``emac``) read sb3-ersac's packaged ``hyperparams/<algo>.yml``.
"""

from sb3_ersac.zoo import register


def main() -> None:
    register()
    from rl_zoo3.train import train

    train()


if __name__ == "__main__":
    main()
