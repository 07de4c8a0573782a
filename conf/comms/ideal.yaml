# Every message answered at once and none lost: the mechanism clears each slot as it is (no
# negotiation clock, no comms columns in the results).
name: ideal
clock: instant
