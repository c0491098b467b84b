"""``python -m sb3_ersac.enjoy``: rl-zoo3's ``enjoy`` with sb3-ersac's algorithms registered explicitly.

Same arguments as ``python -m rl_zoo3.enjoy``, e.g.::

    python -m sb3_ersac.enjoy --algo ersac --env Hopper-v5 -f logs/ --no-render -n 5000

rl-zoo3 loads ``ersac`` with ``ERSAC.load`` and its saved ``buffer_size`` (it forces ``buffer_size=1``
only for its own off-policy algorithms), so the agent acts with the episodic memory saved in the zip.
"""

from sb3_ersac.zoo import register


def main() -> None:
    register()
    from rl_zoo3.enjoy import enjoy

    enjoy()


if __name__ == "__main__":
    main()
