<?xml version="1.0" encoding="UTF-8"?>
<!-- Paper scenario: 4-way one-lane priority junction, 100 m approaches and 50 m exits measured from the
     junction border (SUMO's junction is 7.2 m from the centre, so X_in sits at 107.2 m and X_out at 57.2 m), 13.89 m/s.
     X2C: approach from arm X (S, E, N, W) into the centre; C2X: exit from the centre onto arm X. One lane each,
     equal priorities (netconvert then makes N-S the major road of the priority junction). -->
<edges xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/edges_file.xsd">
    <edge id="S2C" from="S_in" to="C" numLanes="1" speed="13.89"/>
    <edge id="C2S" from="C" to="S_out" numLanes="1" speed="13.89"/>
    <edge id="E2C" from="E_in" to="C" numLanes="1" speed="13.89"/>
    <edge id="C2E" from="C" to="E_out" numLanes="1" speed="13.89"/>
    <edge id="N2C" from="N_in" to="C" numLanes="1" speed="13.89"/>
    <edge id="C2N" from="C" to="N_out" numLanes="1" speed="13.89"/>
    <edge id="W2C" from="W_in" to="C" numLanes="1" speed="13.89"/>
    <edge id="C2W" from="C" to="W_out" numLanes="1" speed="13.89"/>
</edges>
