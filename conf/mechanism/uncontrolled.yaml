# Every EV at full power from plug-in until full or gone; station limit not enforced.
_target_: evsim.mechanisms.uncontrolled.Uncontrolled
