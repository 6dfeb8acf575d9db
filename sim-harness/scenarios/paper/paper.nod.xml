<?xml version="1.0" encoding="UTF-8"?>
<!-- Paper scenario: 4-way one-lane priority junction, 100 m approaches and 50 m exits measured from the
     junction border (SUMO's junction is 7.2 m from the centre, so X_in sits at 107.2 m and X_out at 57.2 m), 13.89 m/s.
     Centre node C at the origin. Each arm has its own start node (X_in, where the approach edge X2C begins) and
     end node (X_out, where the exit edge C2X ends), both on the arm's axis; netconvert puts the one-lane edges
     1.6 m to the right of that axis (right-hand traffic) and cuts the junction out of them. -->
<nodes xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/nodes_file.xsd">
    <node id="C" x="0.00" y="0.00" type="priority"/>
    <node id="S_in" x="0.00" y="-107.20" type="dead_end"/>
    <node id="S_out" x="0.00" y="-57.20" type="dead_end"/>
    <node id="E_in" x="107.20" y="0.00" type="dead_end"/>
    <node id="E_out" x="57.20" y="0.00" type="dead_end"/>
    <node id="N_in" x="0.00" y="107.20" type="dead_end"/>
    <node id="N_out" x="0.00" y="57.20" type="dead_end"/>
    <node id="W_in" x="-107.20" y="0.00" type="dead_end"/>
    <node id="W_out" x="-57.20" y="0.00" type="dead_end"/>
</nodes>
