"""The project's test machinery, outside the wheel: the README's two commands (``python3 -m testbed demo|test``),
the VM runner that finds or boots a real vcan0 (``testbed.vcan_runner``) and the fork server that pays Python's
imports once per VM boot (``testbed.forkserver``). Standard library only: it runs before the project is installed.
"""
