<?xml version="1.0" encoding="UTF-8"?>
<!-- Reference scenario (the authors' Flow network): 50 m approaches and exits, 30 m/s, see reference.nod.xml.
     X2C: approach from arm X (S, E, N, W) into the centre; C2X: exit from the centre onto arm X. One lane each,
     equal priorities (netconvert then makes N-S the major road of the priority junction). -->
<edges xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/edges_file.xsd">
    <edge id="S2C" from="S" to="C" numLanes="1" speed="30.00"/>
    <edge id="C2S" from="C" to="S" numLanes="1" speed="30.00"/>
    <edge id="E2C" from="E" to="C" numLanes="1" speed="30.00"/>
    <edge id="C2E" from="C" to="E" numLanes="1" speed="30.00"/>
    <edge id="N2C" from="N" to="C" numLanes="1" speed="30.00"/>
    <edge id="C2N" from="C" to="N" numLanes="1" speed="30.00"/>
    <edge id="W2C" from="W" to="C" numLanes="1" speed="30.00"/>
    <edge id="C2W" from="C" to="W" numLanes="1" speed="30.00"/>
</edges>
