# TI AWR1843BOOST (and IWR1843BOOST): 3 TX, 4 RX on the board's patch antennas.
# Positions in half-wavelengths in the radar frame: p_y grows to the LEFT when the board is mounted
# with its antennas facing forward and the RX row running right-to-left as RX0..RX3 (TI's user
# guide figure, seen from the front). A board mounted the other way round mirrors p_y: give a
# board file with p_y negated (docs/radar-profile.md shows how to check with a corner reflector).
# RX0..RX3 are lambda/2 apart; TX0 and TX2 are 2 lambda apart in azimuth, so TDM-MIMO with
# TX0 then TX2 gives 8 azimuth elements p_y = 0..7; TX1 sits lambda to the left of TX0 and
# lambda/2 up, giving 4 elevated elements at p_y = 2..5, p_z = 1.
name: awr1843boost
n_tx: 3
n_rx: 4
elements:
  - {tx: 0, rx: 0, p_y: 0, p_z: 0}
  - {tx: 0, rx: 1, p_y: 1, p_z: 0}
  - {tx: 0, rx: 2, p_y: 2, p_z: 0}
  - {tx: 0, rx: 3, p_y: 3, p_z: 0}
  - {tx: 2, rx: 0, p_y: 4, p_z: 0}
  - {tx: 2, rx: 1, p_y: 5, p_z: 0}
  - {tx: 2, rx: 2, p_y: 6, p_z: 0}
  - {tx: 2, rx: 3, p_y: 7, p_z: 0}
  - {tx: 1, rx: 0, p_y: 2, p_z: 1}
  - {tx: 1, rx: 1, p_y: 3, p_z: 1}
  - {tx: 1, rx: 2, p_y: 4, p_z: 1}
  - {tx: 1, rx: 3, p_y: 5, p_z: 1}
