<?xml version='1.0' encoding='UTF-8'?>
<!-- drift_observer layout for PlotJuggler (Jazzy); topics under their default names.
     plotjuggler -d BAG -l drift_observer.plotjuggler.xml   (docs/viewers.md)
     "nox/drift +2 std" / "-2 std" are custom math series (Lua) from nox/drift and
     nox/drift_std. The diagnostics series are named by PlotJuggler's DiagnosticArray
     parser: /diagnostics/<hardware_id>/<status name>/<key>, here for the node
     /drift_observer. The drift map tab shows every node of the default 5 x 5 grid
     (data[i], speed-major: i = speed index * 5 + fuel index) over time. -->
<root>
 <tabbed_widget name="Main Window" parent="main_window">
  <Tab tab_name="NOx and drift" containers="1">
   <Container>
    <DockSplitter orientation="-" sizes="0.4;0.3;0.3" count="3">
     <DockArea name="NOx: model, sensor, estimate, map estimate (ppm)">
      <plot style="Lines" mode="TimeSeries" flip_x="false" flip_y="false">
       <range top="1" bottom="0" left="0" right="1"/>
       <limitY/>
       <curve name="/nox/model/data" color="#1f77b4"/>
       <curve name="/nox/sensor/data" color="#d62728"/>
       <curve name="/nox/estimate/data" color="#1ac938"/>
       <curve name="/nox/estimate_map/data" color="#ff7f0e"/>
      </plot>
     </DockArea>
     <DockArea name="drift with its +-2 std band (ppm)">
      <plot style="Lines" mode="TimeSeries" flip_x="false" flip_y="false">
       <range top="1" bottom="0" left="0" right="1"/>
       <limitY/>
       <curve name="/nox/drift/data" color="#1f77b4"/>
       <curve name="nox/drift +2 std" color="#d62728"/>
       <curve name="nox/drift -2 std" color="#1ac938"/>
      </plot>
     </DockArea>
     <DockArea name="diagnostics">
      <plot style="Lines" mode="TimeSeries" flip_x="false" flip_y="false">
       <range top="1" bottom="0" left="0" right="1"/>
       <limitY/>
       <curve name="/diagnostics//drift_observer//drift_observer: NOx drift observer/level" color="#1f77b4"/>
       <curve name="/diagnostics//drift_observer//drift_observer: NOx drift observer/drift_ppm" color="#d62728"/>
       <curve name="/diagnostics//drift_observer//drift_observer: NOx drift observer/drift_std_ppm" color="#1ac938"/>
       <curve name="/diagnostics//drift_observer//drift_observer: NOx drift observer/model_rate_hz" color="#ff7f0e"/>
       <curve name="/diagnostics//drift_observer//drift_observer: NOx drift observer/sensor_rate_hz" color="#9467bd"/>
       <curve name="/diagnostics//drift_observer//drift_observer: NOx drift observer/sensor_age_s" color="#17becf"/>
       <curve name="/diagnostics//drift_observer//drift_observer: NOx drift observer/rejected_model" color="#bcbd22"/>
       <curve name="/diagnostics//drift_observer//drift_observer: NOx drift observer/rejected_sensor" color="#f14cc1"/>
      </plot>
     </DockArea>
    </DockSplitter>
   </Container>
  </Tab>
  <Tab tab_name="drift map" containers="1">
   <Container>
    <DockSplitter orientation="-" sizes="1" count="1">
     <DockArea name="drift map nodes, nox/drift_map data[i] (ppm)">
      <plot style="Lines" mode="TimeSeries" flip_x="false" flip_y="false">
       <range top="1" bottom="0" left="0" right="1"/>
       <limitY/>
       <curve name="/nox/drift_map/data[0]" color="#1f77b4"/>
       <curve name="/nox/drift_map/data[1]" color="#d62728"/>
       <curve name="/nox/drift_map/data[2]" color="#1ac938"/>
       <curve name="/nox/drift_map/data[3]" color="#ff7f0e"/>
       <curve name="/nox/drift_map/data[4]" color="#9467bd"/>
       <curve name="/nox/drift_map/data[5]" color="#17becf"/>
       <curve name="/nox/drift_map/data[6]" color="#bcbd22"/>
       <curve name="/nox/drift_map/data[7]" color="#f14cc1"/>
       <curve name="/nox/drift_map/data[8]" color="#1f77b4"/>
       <curve name="/nox/drift_map/data[9]" color="#d62728"/>
       <curve name="/nox/drift_map/data[10]" color="#1ac938"/>
       <curve name="/nox/drift_map/data[11]" color="#ff7f0e"/>
       <curve name="/nox/drift_map/data[12]" color="#9467bd"/>
       <curve name="/nox/drift_map/data[13]" color="#17becf"/>
       <curve name="/nox/drift_map/data[14]" color="#bcbd22"/>
       <curve name="/nox/drift_map/data[15]" color="#f14cc1"/>
       <curve name="/nox/drift_map/data[16]" color="#1f77b4"/>
       <curve name="/nox/drift_map/data[17]" color="#d62728"/>
       <curve name="/nox/drift_map/data[18]" color="#1ac938"/>
       <curve name="/nox/drift_map/data[19]" color="#ff7f0e"/>
       <curve name="/nox/drift_map/data[20]" color="#9467bd"/>
       <curve name="/nox/drift_map/data[21]" color="#17becf"/>
       <curve name="/nox/drift_map/data[22]" color="#bcbd22"/>
       <curve name="/nox/drift_map/data[23]" color="#f14cc1"/>
       <curve name="/nox/drift_map/data[24]" color="#1f77b4"/>
      </plot>
     </DockArea>
    </DockSplitter>
   </Container>
  </Tab>
  <currentTabIndex index="0"/>
 </tabbed_widget>
 <use_relative_time_offset enabled="1"/>
 <customMathEquations>
  <snippet name="nox/drift +2 std" language="lua">
   <global></global>
   <function>return value + 2 * v1</function>
   <linked_source>/nox/drift/data</linked_source>
   <additional_sources>
    <v1>/nox/drift_std/data</v1>
   </additional_sources>
  </snippet>
  <snippet name="nox/drift -2 std" language="lua">
   <global></global>
   <function>return value - 2 * v1</function>
   <linked_source>/nox/drift/data</linked_source>
   <additional_sources>
    <v1>/nox/drift_std/data</v1>
   </additional_sources>
  </snippet>
 </customMathEquations>
 <snippets/>
</root>
