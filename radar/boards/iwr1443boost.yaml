# TI IWR1443BOOST (and AWR1443BOOST): 3 TX, 4 RX, the same virtual layout as the xWR1843BOOST:
# RX lambda/2 apart, the outer TXs (TX0, TX2 in channelCfg's bit order) 2 lambda apart in azimuth,
# the middle TX (TX1) lambda/2 up and lambda to the left of TX0. The 1443 streams over 4 LVDS lanes:
# import its captures with `--lanes 4`. Sign of p_y: as in awr1843boost.yaml.
name: iwr1443boost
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
